"""An absolute plan in the daemon (Tang et al.: spots in the base frame, for a static target).

**Loading** (:func:`spots_for_robot`): every spot is checked against the configured robot
before anything is accepted, and a refusal names the spot and the joint. For ``xyz_stage`` the
spot's joints are the stage's, solved from its focus through the kinematics the moves use (the
plan file's 5-DOF ``joints`` and ``pose`` are not the stage's); for ``five_dof_parallel`` the
pose goes through the inverse kinematics with the joints' ranges, the file's ``joints`` must
agree with it, and the focus they give must be the spot's. Every path from one spot to the
next is sampled and checked as a ``move`` is (:func:`niuts_daemon.robot.motion.plan`).

**Running** (:class:`AbsoluteRun`): the cycle steps it once per cycle while IRRADIATING
(:meth:`niuts_daemon.cycle.Cycle._absolute`). Its :class:`~niuts_daemon.planning.execute.PlanExecutor`
decides the phase and the level it *requests*; the robot goes to each spot as a ``move``
motion (:class:`~niuts_daemon.robot.motion.Motion`: the trajectory within the joints' speed and
acceleration, through the cycle's setpoint path), then holds the spot's joints. The servo
error the power law and the interlocks judge is the spot's pose error (the spot minus the
focus the drives report) together with each plane's own view of it: the tracked target at
the run's start (``target_ref``) is where the static target was when the plan began, so
``spot - target_ref`` is the spot's offset from the tracked target, which the early per-plane
screen and :func:`~niuts_daemon.stages.plane_error` use as they do for a relative plan's
spot. The image monitoring holds while frames are fresh, every plane is trusted with its
correlation above ``target.min_correlation``, and the tracked target has not moved from
``target_ref`` by more than the power law's limit (a static plan's target that moves gets no
power). With ``target.plan_reference = "spot"`` the templates and ``target_ref`` are taken
again at each spot once it has settled (:attr:`AbsoluteRun.recut`, before its power): spots
further out of the imaging plane than its speckle stays correlated (about 2 mm) are then
monitored against their own start. A plan loaded with its planning scan (the volume its spots
were planned on, :mod:`niuts_daemon.planning.registration`) is also checked at each spot, on
the first frame with a trusted target after the spot has settled: that frame's ROIs against
the volume resliced at the robot's pose at its capture (:func:`check_views`, in a thread of
its own; the cycle applies the result, :meth:`AbsoluteRun.apply_planning`). The spot's
reference is that frame's target. Until a check has held, the monitoring fails; after it, the
tissue's move since the scan counts against the drift budget together with the drift from the
reference. So a patient who moved between spots, or
since the scan, gets no power where the lesion no longer is. The safety verdict stays the last
stage, unchanged.

The record (per spot: the mean focus while power was on, the seconds and level-seconds
delivered) counts the intervals in which the cycle had *written* power on (the previous
cycle's published verdict), as the relative plans' dwell does; it is what
``niuts plan evaluate --delivered`` reads (``niuts ctl plan-record --out FILE``, and the
treatment record's ``plan_complete`` line).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from niuts_daemon.config import RobotConfig
from niuts_daemon.errors import Unreachable
from niuts_daemon.planning.execute import Command, ExecParams, Observation, Phase, PlanExecutor
from niuts_daemon.planning.plan import FORMAT, Plan, PlanError, PlanParams, Spot
from niuts_daemon.planning.registration import PlanMatch, match_planning
from niuts_daemon.robot import motion as M
from niuts_daemon.robot.five_dof import FiveDofParallel
from niuts_daemon.robot.kinematics import Kinematics
from niuts_daemon.robot.trajectory import Trajectory
from niuts_daemon.stages import TargetEstimate
from niuts_daemon.volume.io import Volume

__all__ = ["FORMAT", "AbsoluteRun", "check_views", "spots_for_robot"]

#: the plan's joints must agree with the pose's inverse kinematics this well, mm or deg
JOINTS_AGREE = 1e-3
#: the focus the joints give must be the spot's focus this well, mm
FOCUS_AGREE_MM = 0.05

#: a checked way to a spot: the move's goal (as status shows it) and its trajectory
Leg = tuple[dict, Trajectory]


def _focus(robot: RobotConfig, kin: Kinematics, q: np.ndarray) -> np.ndarray:
    return (kin.forward(q) @ np.append(np.asarray(robot.focus_in_ee_mm, dtype=float), 1.0))[:3]


def _where(i: int, s: dict) -> str:
    f = s["focus_mm"]
    return f"spot {i} (focus ({f[0]:.2f}, {f[1]:.2f}, {f[2]:.2f}) mm)"


def spots_for_robot(
    name: str,
    spots: Sequence[dict],
    robot: RobotConfig,
    kin: Kinematics,
    vmax: np.ndarray,
    amax: np.ndarray,
    legs: list[Leg | None] | None = None,
) -> Plan:
    """The plan for the configured robot (its own joints per spot); PlanError names the spot,
    and the joint or the reason, when one is unreachable or inconsistent. ``spots``: the
    request's (``focus_mm``, ``level``, ``duration_s``, ``cooling_s``, and for the 5-DOF robot
    ``pose`` and optionally ``joints``). ``legs``, when given, gets the checked way to every
    spot from the one before (None for the first), for :class:`AbsoluteRun`."""
    if not spots:
        raise PlanError("the plan has no spots")
    five = isinstance(kin, FiveDofParallel)
    out: list[Spot] = []
    for i, s in enumerate(spots):
        focus = np.asarray(s["focus_mm"], dtype=float)
        try:
            if five:
                if s.get("pose") is None or len(s["pose"]) != 5:
                    raise PlanError(f"{_where(i, s)}: {robot.model} needs the spot's pose (theta, x, y, z, phi)")
                q = kin.inverse(tuple(float(v) for v in s["pose"]))  # type: ignore[attr-defined]
                if s.get("joints") is not None:
                    given = np.asarray(s["joints"], dtype=float)
                    if given.shape != q.shape:
                        raise PlanError(f"{_where(i, s)}: {len(given)} joints for the robot's {len(q)}")
                    j = int(np.argmax(np.abs(given - q)))
                    if abs(given[j] - q[j]) > JOINTS_AGREE:
                        raise PlanError(
                            f"{_where(i, s)}: joint {kin.joint_names[j]} = {given[j]:.3f} in the plan, "
                            f"{q[j]:.3f} from its pose"
                        )
                move = [float(v) for v in s["pose"]]
            else:
                q = kin.solve_focus(focus, np.asarray(robot.home, dtype=float))
                move = [float(v) for v in focus]
            kin.check(q)
        except Unreachable as exc:
            raise PlanError(f"{_where(i, s)} is unreachable for {robot.model}: {exc}") from None
        off = float(np.linalg.norm(_focus(robot, kin, q) - focus))
        if off > FOCUS_AGREE_MM:
            raise PlanError(f"{_where(i, s)}: its pose puts the focus {off:.3f} mm from its focus_mm")
        leg: Leg | None = None
        if out:  # the way there from the spot before, sampled as a move is
            try:
                planned = M.move(robot, kin, np.asarray(out[-1].joints), move)
                leg = (planned.goal, M.plan(planned, vmax, amax))
            except Unreachable as exc:
                raise PlanError(f"{_where(i, s)}: the way from spot {i - 1}: {exc}") from None
        if legs is not None:
            legs.append(leg)
        pose = tuple(float(v) for v in s["pose"]) if s.get("pose") is not None else (math.nan,) * 5
        out.append(
            Spot(
                int(s.get("plane", 0)),
                (float(focus[0]), float(focus[1]), float(focus[2])),
                pose,  # type: ignore[arg-type]
                tuple(float(v) for v in q),
                (0.0, 0.0, 1.0),
                float(s["level"]),
                float(s["duration_s"]),
                float(s.get("cooling_s", 0.0)),
            )
        )
    zs = tuple(sorted({round(sp.focus_mm[2], 6) for sp in out}))
    return Plan(name, PlanParams(), zs, out)


def check_views(
    volume: Volume, views: Sequence[tuple], search_mm: float, min_score: float, budget_mm: float
) -> PlanMatch:
    """One frame of every plane against the planning scan: ``views`` are (image, roi,
    pix_to_base at its capture, pixel spacing). A plane that fails fails it; else the planes'
    in-plane moves are combined into one (each plane sees the move's projection on it: the
    least-squares move, as the planes' matches combine in :func:`niuts_daemon.stages.locate`),
    judged against the budget. Any error fails it (closed), naming the error. Pure: the cycle
    runs it in a worker thread."""
    try:
        matches = [
            (match_planning(volume, image, roi, p2b, spacing, search_mm, min_score, budget_mm), p2b)
            for image, roi, p2b, spacing in views
        ]
        bad = [m for m, _ in matches if not m.ok]
        if bad or not matches:
            return bad[0] if bad else PlanMatch(math.nan, None, "no plane to check")
        a = np.zeros((3, 3))
        b = np.zeros(3)
        for m, p2b in matches:
            n = np.asarray(p2b, dtype=float)[:3, 2]
            proj = np.eye(3) - np.outer(n, n) / float(n @ n)
            a += proj
            b += proj @ np.asarray(m.displacement_mm, dtype=float)
        moved = np.linalg.lstsq(a, b, rcond=None)[0]
        score = min(m.score for m, _ in matches)
        dist = float(np.linalg.norm(moved))
        why = (
            ""
            if dist <= budget_mm
            else f"the tissue moved {dist:.2f} mm from the planning scan (budget {budget_mm:.2f} mm)"
        )
        return PlanMatch(score, moved, why)
    except Exception as exc:  # noqa: BLE001 - a check that cannot be made fails: no power
        return PlanMatch(math.nan, None, f"the check could not be made: {type(exc).__name__}: {exc}")


class AbsoluteRun:
    """An absolute plan being executed: its executor, the spot's motion, the target's
    reference, and what the cycle last decided (for status)."""

    def __init__(
        self,
        plan: Plan,
        robot: RobotConfig,
        kin: Kinematics,
        vmax: np.ndarray,
        amax: np.ndarray,
        params: ExecParams | None = None,
        legs: Sequence[Leg | None] = (),
        per_spot_reference: bool = False,
        volume: Volume | None = None,
        volume_name: str = "",
    ):
        self.plan = plan
        self.per_spot_reference = per_spot_reference
        self.recut = False  # the cycle is to cut the planes' templates again (``per_spot_reference``)
        self.volume = volume  # the planning scan, base frame (None: the plan came without it)
        self.volume_name = volume_name
        self.plan_check_pending = False  # the cycle is to check the next frame against the planning scan
        self.plan_match: PlanMatch | None = None  # this spot's check, once made
        self.plan_checked_t = -math.inf  # when it was made (monotonic s)
        self.check_epoch = 0  # counts the resets of this spot's check: a result made before one is dropped
        self.robot = robot
        self.kin = kin
        self.vmax, self.amax = vmax, amax
        self.executor = PlanExecutor(plan, params)
        five = isinstance(kin, FiveDofParallel)  # what a move to each spot takes: its pose, or the stage's focus
        self.moves = [list(s.pose) if five else list(s.focus_mm) for s in plan.spots]
        self.legs = list(legs)  # the checked way to each spot from the one before: nothing to plan in the cycle
        self.ready: tuple[int, Leg] | None = None  # the way to the current spot from where fire found the robot
        self.motion: M.Motion | None = None
        self.motion_spot: int | None = None
        self.target_ref: np.ndarray | None = None
        self.stepping = False  # stepped by the last cycle (False: paused, or not started)
        self.last: Command | None = None
        self.monitor_why = "not started"
        self.reported = 0  # spots whose completion the operations have recorded
        self.closed = False  # the operations have recorded the plan's end

    @property
    def name(self) -> str:
        """The plan's name."""
        return self.plan.name

    @property
    def finished(self) -> bool:
        """Every spot delivered (DONE) or the plan ABORTED."""
        return self.executor.finished

    @property
    def offset_mm(self) -> np.ndarray | None:
        """The current spot's offset from the tracked target's reference (None before it is known)."""
        if self.target_ref is None or not self.stepping or self.finished:
            return None
        return np.asarray(self.plan.spots[self.executor.spot].focus_mm, dtype=float) - self.target_ref

    @property
    def waiting_at_spot(self) -> bool:
        """At a settled spot (IRRADIATE) whose image monitoring did not hold last cycle."""
        return bool(self.monitor_why) and self.last is not None and self.last.phase is Phase.IRRADIATE

    def pause(self) -> None:
        """The cycle does not step it now (not IRRADIATING): the spot's motion is dropped (its
        axes hold) and the next step resumes (:meth:`PlanExecutor.resume`)."""
        if self.stepping:
            self.stepping = False
            if self.motion is not None and not self.motion.finished:
                self.motion.end("stopped", "the plan paused")
            self.motion = None
        if self.volume is not None:  # whatever is checked after the pause is checked again
            self.plan_match = None
            self.plan_check_pending = False
            self.check_epoch += 1

    def monitor(
        self,
        fresh: bool,
        trusted: Sequence[bool],
        min_score: float,
        threshold: float,
        target_mm: np.ndarray | None,
        drift_limit_mm: float,
    ) -> bool:
        """Whether the image monitoring holds this cycle (the reason in :attr:`monitor_why`);
        the tracked target's reference is taken from the first trusted estimate (with a
        planning scan: from the first one on a frame the check was made on)."""
        why = ""
        if not fresh:
            why = "frames not fresh"
        elif not trusted or not all(trusted):
            why = "tracking not trusted"
        elif not (math.isfinite(min_score) and min_score >= threshold):
            why = f"correlation {min_score:.3f} under {threshold:g}"
        elif target_mm is None:
            why = "no target estimate"
        elif self.volume is not None and (self.plan_match is None or not self.plan_match.ok):
            why = (
                "the spot is not yet checked against the planning scan"
                if self.plan_match is None
                else f"planning scan: {self.plan_match.why}"
            )
        elif self.target_ref is None and self.volume is not None:
            # the reference is taken only from a frame the check was made on (apply_planning): a
            # move between the check and the reference would be in neither the check nor the drift
            self.plan_check_pending = True
            why = "the spot's reference waits for a frame checked against the planning scan"
        else:
            if self.target_ref is None:
                self.target_ref = np.asarray(target_mm, dtype=float).copy()
            drift = float(np.linalg.norm(np.asarray(target_mm) - self.target_ref))
            since_scan = self.plan_match.moved_mm if self.volume is not None and self.plan_match is not None else 0.0
            if drift + since_scan > drift_limit_mm:
                why = f"the target moved {drift:.2f} mm from where it was at the plan's start" + (
                    f", and {since_scan:.2f} mm from the planning scan before" if self.volume is not None else ""
                )
        self.monitor_why = why
        return not why

    def check_planning(
        self,
        views: Sequence[tuple],
        search_mm: float,
        min_score: float,
        budget_mm: float,
        target_mm: np.ndarray | None,
    ) -> None:
        """The check made here and now (:func:`check_views`) and applied (:meth:`apply_planning`);
        the cycle makes it in a worker thread instead, off its deadline."""
        assert self.volume is not None, "no planning scan"
        self.plan_check_pending = False
        self.apply_planning(
            check_views(self.volume, views, search_mm, min_score, budget_mm), target_mm, self.check_epoch
        )

    def apply_planning(self, match: PlanMatch, target_mm: np.ndarray | None, epoch: int) -> bool:
        """A check made on one frame: ``target_mm``, that frame's tracked target when it was
        trusted. Dropped (False) when the spot's check was reset since (a new spot, a pause).
        The spot's reference (with per-spot references; else the plan's, if not yet taken) is
        that frame's target: no move can fall between the check and the reference."""
        if epoch != self.check_epoch:
            return False
        self.plan_match = match
        if self.per_spot_reference or self.target_ref is None:
            self.target_ref = None if target_mm is None else np.asarray(target_mm, dtype=float).copy()
        return True

    def step(
        self, t: float, focus_mm: np.ndarray, monitor_ok: bool, power_on: bool, level: float, on_s: float | None = None
    ) -> Command:
        """The executor's command for this cycle (resuming first after a pause), told what the
        output held since the last step (``on_s``: power went off that long into the interval)."""
        if not self.stepping:
            self.executor.resume(t)
            self.stepping = True
        f = (float(focus_mm[0]), float(focus_mm[1]), float(focus_mm[2]))
        prev = self.last
        cmd = self.executor.step(Observation(t, f, monitor_ok, power_on, level if power_on else 0.0, on_s))
        if (
            self.per_spot_reference
            and cmd.phase is Phase.IRRADIATE
            and (prev is None or prev.phase is not Phase.IRRADIATE or prev.spot != cmd.spot)
        ):
            # settled at a new spot: the monitoring's reference is taken here, from the frames of
            # this pose; no power until it is (this cycle's monitoring judged the old one)
            self.target_ref = None
            self.recut = True
            cmd = replace(cmd, level=0.0, reason="taking the spot's monitoring reference")
        if (
            self.volume is not None
            and cmd.phase is Phase.IRRADIATE
            and (prev is None or prev.phase is not Phase.IRRADIATE or prev.spot != cmd.spot)
        ):
            # settled at a new spot (or back at it after a pause): checked against the planning
            # scan on the next frame, before any power here
            self.plan_match = None
            self.plan_check_pending = True
            self.check_epoch += 1
            cmd = replace(cmd, level=0.0, reason="checking the spot against the planning scan")
        self.last = cmd
        return cmd

    def prepare(self, q: np.ndarray) -> None:
        """Before fire (outside the cycle): the way from the measured joints ``q`` to the
        current spot, checked and timed, so that the cycle has nothing to plan (a long move
        on the 5-DOF robot takes milliseconds of IK). Raises Unreachable."""
        self.ready = (self.executor.spot, self._plan(q, self.executor.spot))

    def _plan(self, q: np.ndarray, spot: int) -> Leg:
        planned = M.move(self.robot, self.kin, np.asarray(q, dtype=float), self.moves[spot])
        return planned.goal, M.plan(planned, self.vmax, self.amax)

    def motion_for(self, cmd: Command, q: np.ndarray) -> M.Motion | None:
        """The motion that takes the robot to the command's spot: the current one, or a new
        one from the measured joints ``q`` (a new spot, after a pause, or after a motion that
        ended short of its goal): the way fire prepared or the plan's leg from the spot
        before when it starts where the robot is, else planned now. None when the command has
        no joints. Raises Unreachable."""
        if cmd.joints is None:
            return None
        m = self.motion
        if m is None or self.motion_spot != cmd.spot or (m.finished and m.phase != "done"):
            q = np.asarray(q, dtype=float)
            ways = [self.ready[1] if self.ready is not None and self.ready[0] == cmd.spot else None]
            ways.append(self.legs[cmd.spot] if cmd.spot < len(self.legs) else None)
            leg = next((w for w in ways if w is not None and np.all(np.abs(w[1].start - q) <= M.TOLERANCE)), None)
            goal, traj = leg if leg is not None else self._plan(q, cmd.spot)
            m = self.motion = M.Motion("plan", {"spot": cmd.spot, **goal}, traj, self.kin.joint_names)
            self.motion_spot = cmd.spot
            self.ready = None
        return m

    def aimed(self, est: TargetEstimate, plane_errors: tuple[float | None, ...]) -> TargetEstimate:
        """The estimate judged for power: the servo error is the spot's pose error (the spot
        minus the focus the drives report), with each plane's own view of it."""
        spot = np.asarray(self.plan.spots[self.executor.spot].focus_mm, dtype=float)
        return replace(est, error_mm=spot - np.asarray(est.focus_mm), follow_mm=None, plane_errors_mm=plane_errors)

    def abort(self, why: str) -> None:
        """End the plan (ABORTED) with the reason."""
        self.executor.abort(why)

    def delivered(self) -> dict:
        """The record ``niuts plan evaluate --delivered`` reads, with the plan's name."""
        return {"plan": self.plan.name, "format": "niuts-delivered", **self.executor.delivered_json()}

    def status(self) -> dict:
        """Spot i of n, the phase, the spot's delivered and planned seconds, why power is not
        requested, and how many spots are done."""
        ex = self.executor
        spot = self.plan.spots[ex.spot]
        rec = ex.records[ex.spot]
        return {
            "name": self.plan.name,
            "kind": "absolute",
            "spots": len(self.plan.spots),
            "done": ex.completed(),
            "spot": ex.spot,
            "phase": ex.phase.value,
            "running": self.stepping and not self.finished,
            "delivered_s": round(rec.delivered_s, 3),
            "duration_s": spot.duration_s,
            "focus_mm": list(spot.focus_mm),
            "why": (self.last.reason if self.last is not None else "not started")
            if ex.phase is not Phase.ABORTED
            else ex.reason,
            "monitor": self.monitor_why or "holds",
            "planning_scan": None
            if self.volume is None
            else {
                "volume": self.volume_name,
                "checked": self.plan_match is not None,
                "score": None
                if self.plan_match is None or not math.isfinite(self.plan_match.score)
                else round(self.plan_match.score, 3),
                "moved_mm": None
                if self.plan_match is None or self.plan_match.displacement_mm is None
                else round(self.plan_match.moved_mm, 3),
                "why": "" if self.plan_match is None else self.plan_match.why,
            },
            "total_delivered_s": round(sum(r.delivered_s for r in ex.records), 3),
        }
