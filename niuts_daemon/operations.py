"""What the operator can ask of a running service: the control socket's commands, in one
place, independent of the transport (``control.py`` is the socket).

Every command returns a result dict or raises :class:`Refused` with a reason a person can act
on. None of them can turn power on by itself: arming and firing only change the supervisor's
mode, and the cycle's interlocks decide, every frame, whether power may be on.

:class:`Operations` acts on the supervisor and the operator's :class:`~niuts_daemon.cycle.Controls`,
and asks the rest of the running service only through :class:`RunningService`, a narrow
declared interface (the :class:`~niuts_daemon.service.Service` implements it; tests use fakes).
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import os
import queue
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import structlog

from drivers.base import DeviceState
from niuts_daemon.config import Config
from niuts_daemon.cycle import Controls, CycleOutcome
from niuts_daemon.errors import OperatorError, Unreachable
from safety.supervisor import Supervisor

log = structlog.get_logger("operations")


class Refused(OperatorError):
    """A command that cannot be carried out now; the message says why."""


@dataclass
class PlanRun:
    """A treatment plan: spots relative to the tracked target, each irradiated for its dwell
    time (counted only while power is actually on)."""

    name: str
    spots: list[dict]
    index: int = 0
    dwell_done_s: float = 0.0
    energy_level_s: float = 0.0
    done: list[dict] = field(default_factory=list)
    running: bool = False

    @property
    def current(self) -> dict | None:
        """The spot being irradiated, None once the plan is done."""
        return self.spots[self.index] if self.index < len(self.spots) else None

    @property
    def finished(self) -> bool:
        """Every spot has had its dwell time."""
        return self.index >= len(self.spots)


class TemplateJob:
    """Record the pre-operative clip from the live frames to disk, then build every plane's
    robust template from it in a separate process.

    The cycle's tap only queues references to the frames; a writer thread appends them to one
    raw file per plane (``DIR/preop-TIME/PLANE.u8`` with ``meta.json``: shape and capture
    times), and the builder process maps those files. Nothing big is copied or pickled on the
    event loop (58 MB of frames pickled to the builder stalled the cycle past its watchdog),
    and the clip stays on disk with the treatment's other files."""

    def __init__(self, planes: Sequence[str], seconds: float, rois: Sequence[Sequence[int]], directory: Path):
        self.seconds = seconds
        self.rois = rois
        self.planes = list(planes)
        self.dir = directory
        self.times: list[float] = []
        self.phase = "recording"
        self.progress = 0.0
        self.t0: float | None = None
        self.shape: tuple[int, int] | None = None
        self.rest: Any = None  # the clip's reference frame (template.RestFrame), once chosen
        self._q: queue.Queue = queue.Queue()

    def tap(self, frames) -> None:
        """Called with every cycle's frames (from the cycle outcome): queues references, nothing more."""
        if self.phase != "recording":
            return
        t = frames[0].t_capture
        if self.t0 is None:
            self.t0 = t
            self.shape = frames[0].image.shape
        if any(f.image.shape != self.shape for f in frames):
            return  # a plane of another size cannot join the clip; the build would refuse it
        self._q.put([f.image for f in frames])
        self.times.append(t)
        self.progress = min(1.0, (t - self.t0) / self.seconds)
        if t - self.t0 >= self.seconds:
            self.phase = "building"
            self._q.put(None)

    def _write(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        files = [open(self.dir / f"{name}.u8", "wb") for name in self.planes]
        try:
            while True:
                item = self._q.get()
                if item is None:
                    return
                for f, img in zip(files, item, strict=True):
                    f.write(np.ascontiguousarray(img).data)  # the write releases the GIL
        finally:
            for f in files:
                f.close()

    def status(self) -> dict:
        """Phase, progress, frames so far, and where the clip goes."""
        return {
            "phase": self.phase,
            "progress": round(self.progress, 3),
            "frames": len(self.times),
            "seconds": self.seconds,
            "clip": str(self.dir),
        }

    async def run(self) -> list:
        """Record the clip (the cycle's tap feeds it), then build each plane's template."""
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        writer = asyncio.get_running_loop().run_in_executor(None, self._write)
        try:  # Operations.on_outcome hands this job every cycle's frames while it records
            t_end = time.monotonic() + self.seconds * 2 + 5
            while self.phase == "recording":
                if time.monotonic() > t_end:
                    raise Refused(
                        f"the pre-operative clip got only {len(self.times)} frames in {self.seconds * 2 + 5:.0f} s"
                    )
                await asyncio.sleep(0.1)
        finally:
            if self.phase == "recording":
                self.phase = "stopped"  # no more frames taken
            self._q.put(None)
            await writer
        assert self.shape is not None, "recording ended with frames"  # else the wait above raised
        t = np.asarray(self.times) - self.times[0]
        meta = {
            "planes": self.planes,
            "shape": list(self.shape),
            "t0_monotonic": self.t0,
            "dtype": "uint8",
            "t_s": t.tolist(),
            "rois": self.rois,
        }
        (self.dir / "meta.json").write_text(json.dumps(meta))
        loop = asyncio.get_running_loop()
        # the build is seconds of CPU: at the lowest priority, so that the cycle (and, here, the
        # simulated room) keep their cores on a 2-core machine
        with ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=os.nice, initargs=(19,)
        ) as pool:
            paths = [str(self.dir / f"{name}.u8") for name in self.planes]
            self.rest = await loop.run_in_executor(pool, _rest, paths, tuple(self.shape), t, self.rois)
            k = self.rest.frame
            log.info("template_reference_frame", **asdict(self.rest))
            meta["reference_frame"] = k  # T_org's frame: a rebuild from this clip starts there
            (self.dir / "meta.json").write_text(json.dumps(meta))
            tpls = []
            for i, path in enumerate(paths):
                tpls.append(await loop.run_in_executor(pool, _build, path, tuple(self.shape), t, self.rois[i], k))
                self.progress = (i + 1) / len(self.planes)
        return tpls


def _clip(path: str, shape, n: int) -> np.ndarray:
    return np.fromfile(path, dtype=np.uint8, count=n * shape[0] * shape[1]).reshape(n, *shape)


def _rest(paths: Sequence[str], shape, t, rois):
    """In the builder process: the clip's reference frame (the breathing's rest, every plane)."""
    from niuts_daemon.tracking import template

    return template.rest_frame([_clip(p, shape, len(t)) for p in paths], t, [tuple(r) for r in rois])


def _build(path: str, shape, t, roi, first: int = 0):
    """In the builder process: the plane's clip from its raw file, from its reference frame
    ``first`` on (T_org is cut there), then the robust template."""
    from niuts_daemon.tracking import template

    frames = _clip(path, shape, len(t))[first:]
    return template.build(list(frames), t[first:] - t[first], tuple(roi))


class RunningService(Protocol):
    """What the operator's commands need of the running service, and nothing more."""

    def latest_outcome(self) -> CycleOutcome | None:
        """The last cycle's outcome (None before the first)."""

    def cycle_counters(self) -> dict[str, int]:
        """The cycle's running counts (cycles, deadline misses, stale waits, ...)."""

    def power_output(self) -> tuple[float, bool]:
        """The level and enable the HIFU output last confirmed."""

    def power_status(self) -> dict[str, Any]:
        """The HIFU output as the module last reported it (level, enable, age), or unknown."""

    def device_report(self) -> list[dict[str, Any]]:
        """Every device: its name, lifecycle state and fault reason."""

    def off_path_ready(self) -> bool:
        """The cycle watchdog runs and holds its own way to turn the output off."""

    def calibration_refusals(self) -> list[str]:
        """Why the measured calibration chain forbids arming, each reason named (empty: it allows it)."""

    def guard_ready(self) -> bool | None:
        """The guard process reports ready (None: no guard is configured, e.g. a simulated output)."""

    def guard_state(self) -> str | None:
        """The guard process's state, for status (None when there is none)."""

    def off_first(self, why: str) -> None:
        """Power off through the trip line now, before anything else (never raises)."""

    def recording_status(self) -> dict[str, Any] | None:
        """The session recording's status, None when not recording."""

    def audit(self, event: str, **values: Any) -> None:
        """Write an event into the treatment record, when one is kept."""

    def power_off_soon(self, why: str) -> None:
        """Schedule the safe state on the output now, ahead of anything queued (does not wait)."""

    async def activate_power_output(self) -> DeviceState | None:
        """Bring the HIFU output from INACTIVE to ACTIVE; the state it is stuck in when it is
        neither (a fault), else None."""

    async def activate_axes(self) -> tuple[str, DeviceState] | None:
        """Enable every INACTIVE drive; (name, state) of the first that is neither INACTIVE nor
        ACTIVE (left as it is), else None."""

    async def reset_faulted_devices(self) -> list[str]:
        """Reset every faulted device that can be (re-enabling drives while following); what
        could not be, as "name: why" lines."""

    def restart_servo(self, keep_moves: bool = False) -> None:
        """The servo restarts from the measured position at the next cycle."""

    @property
    def template_kind(self) -> str:
        """What the planes are tracked with ("robust" or "first frame")."""

    def use_templates(self, tpls: Sequence[Any]) -> None:
        """Track with these robust templates from the next cycle on."""


class Operations:
    """The operator's commands over a running service: arm, fire, stop, acknowledge, plans,
    tracking and following, the pre-operative template, and the status they all read."""

    def __init__(self, cfg: Config, supervisor: Supervisor, controls: Controls, service: RunningService):
        self.cfg = cfg
        self.supervisor = supervisor
        self.controls = controls
        self.svc = service
        self.plan: PlanRun | None = None
        self.template_job: TemplateJob | None = None
        self.template_info: list[dict] | None = None
        self._recent: collections.deque[float] = collections.deque(maxlen=300)  # cycle times, ms
        self._last_t_end: float | None = None
        self._on_s = 0.0  # without a plan: power on without a break, s
        self.unplanned_energy_level_s = 0.0  # without a plan: the session's energy, level x s
        from niuts_daemon.moves import MoveCommands

        self.moves = MoveCommands(cfg, supervisor, controls, service, Refused)  # home, jog, move, rotate, scan
        self.moves.template_running = lambda: self.template_job is not None

    # -- called by the service with every cycle outcome ---------------------------------
    def on_outcome(self, out: CycleOutcome) -> None:
        """Book a cycle: its time, the template clip's frames, and the plan's dwell (counted
        only while power was on), moving to the next spot when one is done."""
        self._recent.append(out.cycle_ms)
        if self.template_job is not None and out.frames:
            self.template_job.tap(out.frames)
        dt = 0.0 if self._last_t_end is None else min(out.t_end - self._last_t_end, 0.1)
        self._last_t_end = out.t_end
        if self.controls.absolute is not None:  # its executor counts what was written (niuts_daemon.absolute_plan)
            self._absolute_outcome()
            return
        p = self.plan
        if p is None:
            self._unplanned(out, dt)
            return
        if not p.running:
            return
        sup = self.supervisor
        if not sup.irradiating:
            return
        if out.verdict.enable and out.verdict.level > 0:
            p.dwell_done_s += dt
            p.energy_level_s += out.verdict.level * dt
        spot = p.current
        if spot is not None and p.dwell_done_s >= spot["dwell_s"]:
            done = {"index": p.index, **spot, "energy_level_s": round(p.energy_level_s, 4)}
            p.done.append(done)
            log.warning("spot_done", plan=p.name, **done)
            self.svc.audit("spot_done", plan=p.name, **done)
            p.index += 1
            p.dwell_done_s = p.energy_level_s = 0.0
            self._aim()
            if p.finished:
                p.running = False
                sup.stop(who="plan", reason="plan complete")
                log.warning("plan_complete", plan=p.name, spots=len(p.done))
                self.svc.audit("plan_complete", plan=p.name, spots=len(p.done))

    def _absolute_outcome(self) -> None:
        """An absolute plan after a cycle: each spot done into the treatment record, and at the
        plan's end (every spot delivered, or aborted) the stop and the delivered record."""
        run = self.controls.absolute
        assert run is not None
        ex = run.executor
        for i in range(run.reported, ex.completed()):
            r = ex.records[i]
            done = {
                "index": i,
                "focus_mm": r.focus_mm(),
                "planned_focus_mm": list(run.plan.spots[i].focus_mm),
                "delivered_s": round(r.delivered_s, 4),
                "energy_level_s": round(r.energy_level_s, 4),
            }
            log.warning("spot_done", plan=run.name, **done)
            self.svc.audit("spot_done", plan=run.name, **done)
        run.reported = max(run.reported, ex.completed())
        if run.finished and not run.closed:
            run.closed = True
            event = "plan_complete" if ex.phase.value == "done" else "plan_aborted"
            if self.supervisor.mode.value != "DISARMED":
                self.supervisor.stop(who="plan", reason=f"plan {'complete' if event == 'plan_complete' else 'aborted'}")
            log.warning(event, plan=run.name, spots=ex.completed(), reason=ex.reason)
            self.svc.audit(event, plan=run.name, reason=ex.reason, delivered=run.delivered())

    def _unplanned(self, out, dt: float) -> None:
        """Without a plan: stop at ``hifu.unplanned_max_continuous_s`` of power on without a
        break, or ``hifu.unplanned_max_energy_level_s`` of energy in the session."""
        h = self.cfg.hifu
        on = self.supervisor.irradiating and out.verdict.enable and out.verdict.level > 0
        if not on:
            self._on_s = 0.0
            return
        self._on_s += dt
        self.unplanned_energy_level_s += out.verdict.level * dt
        why = None
        if self._on_s >= h.unplanned_max_continuous_s:
            why = f"irradiation without a plan for {self._on_s:.1f} s (limit {h.unplanned_max_continuous_s:g} s)"
        elif self.unplanned_energy_level_s >= h.unplanned_max_energy_level_s:
            why = (
                f"energy without a plan {self.unplanned_energy_level_s:.2f} level-s "
                f"(limit {h.unplanned_max_energy_level_s:g})"
            )
        if why is not None:
            log.warning("unplanned_limit", why=why)
            self.stop("unplanned limit")
            self.svc.audit("unplanned_limit", why=why)
            self._on_s = 0.0

    def _aim(self) -> None:
        c = self.controls
        spot = self.plan.current if self.plan is not None and self.plan.running else None
        if spot is None:
            c.aim_offset_mm = None
            c.planned_level = 0.0 if self.plan is not None else self.cfg.hifu.planned_level
        else:
            x, y, z = (float(v) for v in spot["offset_mm"])  # the request schema checks there are three
            c.aim_offset_mm = (x, y, z)
            c.planned_level = float(spot["level"])

    # -- commands ------------------------------------------------------------------------
    def status(self) -> dict:
        """Mode, faults, tracking per plane, servo error, power, verdict, timing, devices."""
        svc = self.svc
        last = svc.latest_outcome()
        sup = self.supervisor
        planes = []
        for i, p in enumerate(self.cfg.imaging.planes):
            tr = last.planes[i] if last is not None and i < len(last.planes) else None
            planes.append(
                {
                    "name": p.name,
                    "state": tr.state if tr is not None else "idle",
                    "correlation": _num(tr.score) if tr is not None else None,
                }
            )
        est = last.estimate if last is not None else None
        recent = sorted(self._recent)
        level, enable = svc.power_output()
        d = {
            "mode": sup.mode.value,
            "faults": dict(sup.faults),
            "tracking": self.controls.tracking,
            "following": self.controls.following,
            "planes": planes,
            "servo_error_mm": _num(est.error_norm) if est is not None else None,
            "limit_mm": self.cfg.target.limit_mm,
            "power": svc.power_status(),  # as the module last reported it, with its age; or unknown
            "verdict": list(last.verdict.reasons) if last is not None else ["no cycle yet"],
            "cycle_ms": {
                "last": _num(last.cycle_ms) if last else None,
                "median": _num(recent[len(recent) // 2]) if recent else None,
                "p99": _num(recent[min(len(recent) - 1, int(0.99 * len(recent)))]) if recent else None,
                "budget": self.cfg.service.cycle_budget_ms,
            },
            "counters": svc.cycle_counters(),
            "devices": svc.device_report(),
            "template": self.template_job.status()
            if self.template_job is not None
            else ({"phase": "ready", "planes": self.template_info} if self.template_info else None),
            "plan": self._plan_status(),
            "motion": self.moves.status(),
            "recording": svc.recording_status(),
            "watchdog_ready": svc.off_path_ready(),
            "guard": svc.guard_state(),
            "t": time.monotonic(),
        }
        if last is not None and last.true_error_mm is not None:
            d["true_error_mm"] = _num(last.true_error_mm)
        return d

    def _plan_status(self) -> dict | None:
        if self.controls.absolute is not None:
            return self.controls.absolute.status()
        p = self.plan
        if p is None:
            return None
        cur = p.current
        return {
            "name": p.name,
            "spots": len(p.spots),
            "done": len(p.done),
            "running": p.running,
            "spot": p.index if cur is not None else None,
            "dwell_s": round(p.dwell_done_s, 3),
            "dwell_goal_s": cur["dwell_s"] if cur else None,
        }

    async def arm(self, who: str, operator: str | None = None) -> dict:
        """DISARMED -> ARMED, with the output active, the watchdog's off path and the guard there.
        ``operator``: the user arming (the control socket's peer), whom fire then compares."""
        if bad := self.svc.calibration_refusals():  # first: before any device is touched
            raise Refused("calibration: " + "; ".join(bad))
        if self.template_job is not None:
            raise Refused("a template acquisition is running: the target may change under it")
        if (moving := self.moves.busy()) is not None:
            raise Refused(moving)
        stuck = await self.svc.activate_power_output()  # refuses when the module's host watchdog is unconfirmed
        if stuck is not None:
            raise Refused(f"the HIFU output is {stuck.value}: acknowledge to reconnect it")
        if not self.svc.off_path_ready():
            raise Refused(
                "the cycle watchdog has no connection to the HIFU output: power could not be cut independently"
            )
        if self.svc.guard_ready() is False:
            raise Refused(
                f"the guard process is not ready ({self.svc.guard_state()}): power could not be cut from outside"
            )
        ok, why = self.supervisor.arm(time.monotonic(), who=who, operator=operator)
        if not ok:
            raise Refused(why)
        return {"mode": self.supervisor.mode.value, "expires_s": self.supervisor.arm_timeout_s}

    async def fire(self, who: str, operator: str | None = None) -> dict:
        """ARMED -> IRRADIATING, and the plan (if any) runs from its current spot. Unless
        configured otherwise, only the operator who armed may fire."""
        if self.template_job is not None:
            raise Refused("a template acquisition is running: the target may change under it")
        if self.plan is not None and self.plan.finished:
            raise Refused(f"plan {self.plan.name!r} is complete: load a plan")
        run = self.controls.absolute
        if run is not None:
            if run.finished:
                raise Refused(f"plan {run.name!r} is {run.executor.phase.value}: load a plan")
            if self.controls.following:
                raise Refused("following is on: follow off first (the absolute plan moves the robot)")
            if not self.controls.tracking:
                raise Refused("tracking is off: the absolute plan's image monitoring needs the target tracked")
            try:  # the way from where the robot is to the spot, planned here, not in the cycle
                run.prepare(self.moves.measured())
            except Unreachable as exc:
                raise Refused(f"plan {run.name!r}: the way to spot {run.executor.spot}: {exc}") from None
            stuck = await self.svc.activate_axes()  # the plan moves the robot: every drive enabled first
            if stuck is not None:
                raise Refused(f"{stuck[0]} is {stuck[1].value}: acknowledge first")
        if (moving := self.moves.busy()) is not None:
            raise Refused(moving)
        ok, why = self.supervisor.fire(time.monotonic(), who=who, operator=operator)
        if not ok:
            raise Refused(why)
        if self.plan is not None:
            self.plan.running = True
        self._on_s = 0.0  # continuous irradiation without a plan counts from here
        self._aim()
        return {"mode": self.supervisor.mode.value, "plan": self._plan_status()}

    def stop(self, who: str) -> dict:
        """Power off through the trip line first, then disarm, then the verified write
        (synchronously: nothing queued runs before it). Never raises."""
        self.svc.off_first(f"stop by {who}")
        self.supervisor.stop(who=who, reason="operator stop")
        self.moves.stop(who)  # the robot's motion ends: no more setpoints, the axes hold
        self.controls.planned_level = 0.0
        if self.plan is not None:
            self.plan.running = False
        if self.controls.absolute is not None:
            self.controls.absolute.pause()  # no more setpoints for its spot; fire resumes it
        self.controls.aim_offset_mm = None
        self.svc.power_off_soon("stop")
        return {"mode": self.supervisor.mode.value}

    async def acknowledge(self, who: str) -> dict:
        """Clear latched faults (never re-energises) and bring faulted devices back."""
        cleared = self.supervisor.acknowledge(who=who)
        problems = await self.svc.reset_faulted_devices()
        self.svc.restart_servo(keep_moves=True)  # the loop as it ran up to the fault is still this loop
        return {"cleared": cleared, "devices_not_recovered": problems}

    async def follow(self, on: bool) -> dict:
        """Start (every drive enabled first) or stop following the target (refused while armed
        or irradiating: stop first)."""
        if not on and self.supervisor.mode.value != "DISARMED":
            raise Refused(f"following off while {self.supervisor.mode.value}: stop first")
        if on and (moving := self.moves.busy()) is not None:
            raise Refused(moving)
        run = self.controls.absolute
        if on and run is not None and not run.finished and self.supervisor.irradiating:
            raise Refused(f"absolute plan {run.name!r} is moving the robot: stop first")
        if on:
            stuck = await self.svc.activate_axes()
            if stuck is not None:
                raise Refused(f"{stuck[0]} is {stuck[1].value}: acknowledge first")
            self.svc.restart_servo(keep_moves=self.controls.following)  # resumed: the same loop; started: a new one
        self.controls.following = on
        return {"following": on}

    def track(self, on: bool) -> dict:
        """Start or stop tracking; stopping it stops irradiation too."""
        if not on:
            self.stop("tracking stop")  # no irradiation without tracking
        self.controls.tracking = on
        return {"tracking": on, "template": self.svc.template_kind}

    def load_plan(self, name: str, spots: list[dict]) -> dict:
        """Load a treatment plan (refused unless DISARMED: the target of the dose must not change
        while power may be on)."""
        self._loadable()
        self._drop_absolute()
        self.plan = PlanRun(name, [dict(s) for s in spots])
        self._aim()
        self.svc.audit("plan_loaded", plan=name, spots=spots)
        log.warning("plan_loaded", plan=name, spots=len(spots))
        return {"plan": self._plan_status()}

    def _loadable(self) -> None:
        if self.supervisor.mode.value != "DISARMED":
            raise Refused(f"a plan cannot be loaded while {self.supervisor.mode.value}: stop first")

    def _drop_absolute(self) -> None:
        """An absolute plan replaced before its end: what it delivered goes into the treatment record."""
        run = self.controls.absolute
        if run is not None and not run.closed:
            run.closed = True
            self.svc.audit("plan_dropped", plan=run.name, delivered=run.delivered())
            log.warning("plan_dropped", plan=run.name, spots_done=run.executor.completed())
        self.controls.absolute = None

    def load_absolute_plan(self, name: str, spots: list[dict], volume: str | None = None, scan: Any = None) -> dict:
        """Load an absolute plan (spots in the base frame, :mod:`niuts_daemon.absolute_plan`),
        every spot checked against the configured robot (refused naming the spot and the joint;
        and unless DISARMED, as a relative plan), with its planning scan when given (refused
        naming the file when it cannot be read). ``scan``: the ``volume`` file already read by
        :func:`read_planning_scan` (the control server reads it in a worker thread: tens of MB,
        gzip'd, would stall the cycles on the event loop); else it is read here."""
        from niuts_daemon.absolute_plan import AbsoluteRun, spots_for_robot
        from niuts_daemon.planning.execute import ExecParams
        from niuts_daemon.planning.plan import PlanError

        self._loadable()
        if (moving := self.moves.busy()) is not None:
            raise Refused(moving)
        mv = self.moves
        legs: list = []
        try:
            plan = spots_for_robot(name, spots, self.cfg.robot, mv.kin, mv.vmax, mv.amax, legs)
        except PlanError as exc:
            raise Refused(str(exc)) from None
        if volume and scan is None:
            scan = read_planning_scan(volume)
        self._drop_absolute()
        self.plan = None
        sc = self.cfg.service  # a late cycle's power is off by then (the stale-frame off): no more is credited
        params = ExecParams(max_interval_s=max(sc.stale_off_periods * sc.frame_period_s, sc.cycle_budget_ms / 1000.0))
        self.controls.absolute = AbsoluteRun(
            plan,
            self.cfg.robot,
            mv.kin,
            mv.vmax,
            mv.amax,
            params,
            legs,
            per_spot_reference=self.cfg.target.plan_reference == "spot",
            volume=scan,
            volume_name=volume or "",
        )
        self._aim()
        self.svc.audit("plan_loaded", plan=name, kind="absolute", spots=spots, volume=volume)
        log.warning("plan_loaded", plan=name, kind="absolute", spots=len(spots), volume=volume)
        return {"plan": self._plan_status()}

    def plan_record(self) -> dict:
        """The absolute plan's delivered record so far (``niuts plan evaluate --delivered``)."""
        if self.controls.absolute is None:
            raise Refused("no absolute plan is loaded")
        return self.controls.absolute.delivered()

    async def template(
        self, seconds: float, rois: Sequence[Sequence[int]] | None, progress: Callable[[dict], Awaitable[None]]
    ) -> dict:
        """Record the pre-operative clip and build each plane's robust template (DISARMED only)."""
        if self.template_job is not None:
            raise Refused("a template acquisition is already running")
        if self.supervisor.mode.value != "DISARMED":
            raise Refused("stop irradiation before recording the pre-operative clip")
        if (moving := self.moves.busy()) is not None:
            raise Refused(f"{moving} (the clip needs the probe still)")
        planes = self.cfg.imaging.planes
        rois = [tuple(r) for r in rois] if rois is not None else [tuple(p.roi_px) for p in planes]
        if len(rois) != len(planes):
            raise Refused(f"{len(rois)} ROIs for {len(planes)} planes")
        clip = Path(self.cfg.recording.directory) / f"preop-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"
        job = self.template_job = TemplateJob([p.name for p in planes], seconds, rois, clip)
        task = asyncio.create_task(job.run(), name="template acquisition")
        try:
            while not task.done():
                await asyncio.wait({task}, timeout=0.5)
                await progress(job.status())
            tpls = task.result()
        except Exception as exc:
            from niuts_daemon.tracking.template import TemplateError

            if isinstance(exc, (Refused, TemplateError)):
                raise Refused(str(exc)) from None
            raise
        finally:
            self.template_job = None
            if not task.done():
                task.cancel()
        self.svc.use_templates(tpls)
        self.template_info = [
            {"plane": p.name, "size": list(t.size), "frames": len(t.t), **_params(t)}
            for p, t in zip(planes, tpls, strict=True)
        ]
        assert job.t0 is not None and job.rest is not None  # the build ran on a recorded clip
        reference = {**asdict(job.rest), "t": job.times[0] + job.rest.t_s}  # t_s counts from the clip's first frame
        log.warning("robust_template_built", planes=self.template_info, clip=str(job.dir), reference=reference)
        # the tracked target is the tissue under each ROI in the clip's reference frame (the
        # breathing's rest), captured at reference["t"] (CLOCK_MONOTONIC)
        return {
            "planes": self.template_info,
            "clip": str(job.dir),
            "clip_start_t": job.t0,
            "reference": reference,
            "reference_t": reference["t"],
        }


def read_planning_scan(volume: str):
    """An absolute plan's planning scan, read and validated (:class:`Refused` naming the file
    and what is wrong with it). Pure file work: callable from a worker thread."""
    from niuts_daemon.planning.registration import planning_volume_problem
    from niuts_daemon.volume.io import read_volume

    try:
        scan = read_volume(volume)
    except Exception as exc:  # noqa: BLE001 - whatever a corrupt file raises (zlib, numpy, ...)
        raise Refused(f"the plan's planning scan {volume!r} cannot be read: {exc}") from None
    why = planning_volume_problem(scan)
    if why:
        raise Refused(f"the plan's planning scan {volume!r}: {why}")
    return scan


def _params(t) -> dict:
    p = t.params
    out = {"method": t.method, "breathing_hz": round(float(p.get("breathing_hz", math.nan)), 3)}
    if "kept_fraction" in p:
        out["mask_kept"] = round(float(p["kept_fraction"]), 3)
    return out


def _num(x):
    if x is None:
        return None
    x = float(x)
    return round(x, 4) if math.isfinite(x) else None
