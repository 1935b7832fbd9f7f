"""The operator's robot commands outside tracking: home, jog, move, rotate, scan.

Mode rules (refused with the reason, nothing moved): a motion starts only while DISARMED, not
following, with no other motion running and the drives' joints known; its goal and every
sample of its path must be reachable (:mod:`niuts_daemon.robot.motion`, naming the joint and
its limit). While it runs, arming, firing and following are refused (:meth:`MoveCommands.busy`).
STOP ends it at once (:meth:`MoveCommands.stop`: the cycle sends no more setpoints, so the axes
hold where they are), as does any latched fault (the cycle's step sees it).

The motion itself is stepped by the cycle (``Controls.motion``), through the setpoint path the
servo uses; :meth:`MoveCommands.wait` only watches it, streaming its progress, and returns the
final joints (done) or raises :class:`MotionFailed` with the reason.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import structlog

from niuts_daemon.config import Config
from niuts_daemon.cycle import Controls
from niuts_daemon.errors import OperatorError, Unreachable
from niuts_daemon.robot import kinematics, trajectory
from niuts_daemon.robot import motion as M
from safety.supervisor import Supervisor

log = structlog.get_logger("moves")

#: how often a running motion's progress is streamed to its requester, s
PROGRESS_EVERY_S = 0.5
#: beyond the motion's own timeout: a motion no cycle steps to its end fails this much later, s
STALL_S = 5.0


class MotionFailed(OperatorError):
    """A motion that started but did not reach its goal (stopped, a fault, a timeout)."""


class MoveCommands:
    """Starts, watches and stops the operator's motions. ``refuse`` raises the operations'
    Refused (passed in, so that this module does not import the operations)."""

    def __init__(
        self,
        cfg: Config,
        supervisor: Supervisor,
        controls: Controls,
        service: Any,
        refuse: Callable[[str], Exception],
    ):
        self.cfg = cfg
        self.supervisor = supervisor
        self.controls = controls
        self.svc = service
        self.refuse = refuse
        self.kin = kinematics.build(cfg.robot)
        self.vmax = np.array([j.max_speed for j in cfg.robot.joints], dtype=float)
        self.amax = trajectory.accelerations(self.vmax, [j.max_accel for j in cfg.robot.joints])
        self._stops = 0  # STOPs so far: a motion whose start awaited across one does not start
        self.template_running: Callable[[], bool] = lambda: False  # the operations' pre-operative clip

    def busy(self) -> str | None:
        """Why arming, firing and following are refused now (a motion runs), else None."""
        m = self.controls.motion
        if m is not None and not m.finished:
            return f"a {m.kind} motion is running ({m.phase}): wait for it or stop first"
        return None

    def status(self) -> dict | None:
        """The current (or last) motion: kind, goal, phase, progress, joints; None before any."""
        m = self.controls.motion
        return m.status() if m is not None else None

    def stop(self, who: str) -> None:
        """End the running motion now (STOP): nothing more is sent, the axes hold. Never raises."""
        self._stops += 1
        m = self.controls.motion
        if m is not None and not m.finished:
            m.end("stopped", f"stopped by {who}")
            log.warning("motion_stopped", kind=m.kind, by=who, q=m.status()["q"])

    def measured(self) -> np.ndarray:
        """The joints as the last cycle read them (refused while they are not known)."""
        last = self.svc.latest_outcome()
        if last is None or len(last.q) != len(self.kin.joint_names) or not np.all(np.isfinite(last.q)):
            raise self.refuse("the joints' positions are not known yet (no cycle has read the drives)")
        return np.asarray(last.q, dtype=float)

    def _check_mode(self) -> None:
        mode = self.supervisor.mode.value
        if mode != "DISARMED":
            raise self.refuse(f"the robot moves outside tracking only while DISARMED (now {mode}): stop first")
        if self.controls.following:
            raise self.refuse("following is on: follow off first")
        if (why := self.busy()) is not None:
            raise self.refuse(why)
        if self.supervisor.faults:
            raise self.refuse(f"faults latched: {sorted(self.supervisor.faults)}; acknowledge first")
        if self.template_running():
            raise self.refuse("a template acquisition is running: the clip needs the probe still")

    async def start(
        self,
        kind: str,
        speed: float | None = None,
        prepare: Callable[[], Awaitable[None]] | None = None,
        **args: Any,
    ) -> M.Motion:
        """Check the mode and the path (refused with the reason: nothing moves), enable the
        drives, run ``prepare`` (a scan's recording), and hand the motion to the cycle.
        ``args``: the kind's own (axis and distance for jog and scan, pose for move, angle_deg
        and about for rotate)."""
        self._check_mode()
        q0 = self.measured()
        robot = self.cfg.robot
        try:
            if kind == "home":
                planned = M.home(robot, self.kin, q0)
            elif kind in ("jog", "scan"):
                planned = M.jog(robot, self.kin, q0, args["axis"], float(args["distance"]))
                if kind == "scan" and planned.unit != "mm":
                    raise Unreachable(f"scan axis {args['axis']!r}: a scan moves the focus along x, y or z")
            elif kind == "move":
                planned = M.move(robot, self.kin, q0, list(args["pose"]))
            elif kind == "rotate":
                planned = M.rotate(robot, self.kin, q0, float(args["angle_deg"]), args.get("about", "phi"))
            else:
                raise self.refuse(f"unknown motion {kind!r}")
            traj = M.plan(planned, self.vmax, self.amax, speed)
        except Unreachable as exc:
            raise self.refuse(str(exc)) from None
        stops = self._stops
        stuck = await self.svc.activate_axes()
        if stuck is not None:
            raise self.refuse(f"{stuck[0]} is {stuck[1].value}: acknowledge first")
        if stops != self._stops:
            raise self.refuse("a STOP came while the drives were being enabled")
        self._check_mode()  # nothing may have changed it while the drives were enabled
        if prepare is not None:
            await prepare()
            if stops != self._stops:
                raise self.refuse("a STOP came while the motion was being prepared")
        m = M.Motion(kind, planned.goal, traj, self.kin.joint_names)
        if speed is not None:
            m.extra["speed"] = speed
        self.controls.motion = m
        log.warning("motion_started", kind=kind, goal=planned.goal, duration_s=round(traj.duration, 3))
        self.svc.audit("motion_started", kind=kind, goal=planned.goal)
        return m

    async def wait(self, m: M.Motion, progress: Callable[[dict], Awaitable[None]] | None = None) -> dict:
        """Until the motion ends: its status every PROGRESS_EVERY_S (``progress``); the final
        status when done, else MotionFailed with the reason and where the joints are."""
        loop = asyncio.get_running_loop()
        next_progress = t_start = loop.time()
        limit = m.traj.duration + m.settle_s + STALL_S  # the cycle's own timeout comes first, while it runs
        while not m.finished:
            if self.supervisor.faults:  # also when no cycle runs to see it
                m.end("failed", f"fault latched: {', '.join(sorted(self.supervisor.faults))}")
                break
            if loop.time() - t_start > limit:  # no cycle stepped it to its end (no frames, no fault)
                m.end("failed", f"{m.kind} timed out: not done {limit:.1f} s after the start ({m.phase})")
                self.supervisor.fault("motion_timeout", m.why)
                break
            if progress is not None and loop.time() >= next_progress:
                next_progress += PROGRESS_EVERY_S
                await progress(m.status())
            await asyncio.sleep(0.05)
        st = m.status()
        log.warning("motion_ended", kind=m.kind, phase=m.phase, why=m.why, q=st["q"])
        self.svc.audit("motion_ended", kind=m.kind, phase=m.phase, why=m.why, q=st["q"])
        if m.phase != "done":
            where = f"the joints hold at {st['q']}" if st["q"] is not None else "nothing had moved"
            raise MotionFailed(f"{m.why}; {where}")
        return st
