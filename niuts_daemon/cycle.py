"""The per-frame cycle: the only place that does device I/O between the pure stages.

    acquire (await frames) -> track -> locate -> servo -> safety verdict -> write

One cycle per frame (per frame pair with two probes). The cycle never waits for a frame
longer than ``stale_frame_periods`` frame periods: a slow or missing frame is a fault, and
power goes off. Frames that queued up while a cycle ran are dropped by the sources (only the
newest is processed), so a late cycle never causes a burst of catch-up cycles. Every stage is
timed; a cycle longer than its budget is a deadline miss, counted and latched as a fault.
Each outcome is published (``latest``) for the watchdog and the status readers.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import structlog

from drivers.base import DeviceState, Frame, FrameSource, MotorAxis, PowerOutput
from niuts_daemon.config import Config
from niuts_daemon.errors import DeviceError, DeviceNotConnected, FrameError, Unreachable
from niuts_daemon.lateness import LateTolerance
from niuts_daemon.power_law import PredictedErrorLaw
from niuts_daemon.robot.chain import image_to_ee
from niuts_daemon.robot.kinematics import Kinematics
from niuts_daemon.stages import (
    MotionCommand,
    PlaneGeom,
    ServoState,
    TargetEstimate,
    aim,
    locate,
    plane_error,
    power_request,
    servo,
)
from niuts_daemon.tracking import plain
from niuts_daemon.tracking.forecast import BreathingPredictor
from safety.interlocks import InterlockInputs, Verdict, evaluate, screen_plane
from safety.supervisor import Supervisor

log = structlog.get_logger("cycle")

STAGES = ("acquire", "track", "locate", "servo", "safety", "write")


@dataclass(frozen=True, slots=True)
class CycleOutcome:
    """What one cycle saw, decided and wrote; published for the watchdog and for status."""

    seq: int
    t_start: float  # CLOCK_MONOTONIC when the cycle's frames were all in
    t_end: float
    stage_ms: dict[str, float]
    cycle_ms: float
    deadline_met: bool
    planes: tuple[plain.PlaneTrack, ...]
    estimate: TargetEstimate | None
    command: MotionCommand
    verdict: Verdict
    true_error_mm: float | None = None
    speed_limited: bool = False
    frames: tuple = ()  # the cycle's frames (references, not copies): for the session recorder
    q: tuple[float, ...] = ()  # the joints as the drives reported them


@dataclass
class CycleCounters:
    """Running counts, for the summary line and the benchmarks."""

    cycles: int = 0
    deadline_misses: int = 0
    stale: int = 0
    repaired: int = 0  # plane pairs re-aligned by dropping the older frame
    faults: int = 0


@dataclass
class Controls:
    """Operator intent the cycle obeys (set by the service / control socket)."""

    tracking: bool = False
    following: bool = False
    planned_level: float = 0.0
    aim_offset_mm: tuple[float, float, float] | None = None  # the current treatment spot, from the target


class Cycle:
    """Runs the cycle over the given devices. Construct, then ``await run(stop)``."""

    def __init__(
        self,
        cfg: Config,
        sources: Sequence[FrameSource],
        axes: Sequence[MotorAxis],
        power: PowerOutput,
        kin: Kinematics,
        supervisor: Supervisor,
        controls: Controls,
        on_outcome: Callable[[CycleOutcome], None] | None = None,
    ):
        self.cfg = cfg
        self.sources = list(sources)
        self.axes = list(axes)
        self.power = power
        self.kin = kin
        self.supervisor = supervisor
        self.controls = controls
        self.on_outcome = on_outcome
        self.cycle_hooks: list[Callable[[], None]] = []
        self.alive_hooks: list[Callable[[], None]] = []  # while waiting for frames (the CAN master's heartbeat)
        self.watchdog_tripped = None  # threading.Event set by the cycle watchdog
        self.watchdog = None  # the CycleWatchdog: power may be on only while it is ready
        self.focus = None  # the HIFU driver's focus link: power may be on only while it is active
        self.alive_t: float | None = None  # CLOCK_MONOTONIC of the cycle's last sign of life (for the watchdog)
        self.record = None  # the session's TreatmentRecord, when the service keeps one
        self._last_power = (0.0, False)
        s = cfg.service
        self.period = s.frame_period_s
        self.budget = s.cycle_budget_ms / 1000.0
        self.stale_after = s.stale_frame_periods * self.period
        self.pair_tol = s.pair_tolerance_ms / 1000.0
        self.geoms = tuple(
            PlaneGeom(image_to_ee(cfg, i), tuple(p.spacing_mm)) for i, p in enumerate(cfg.imaging.planes)
        )
        self.rois = [tuple(p.roi_px) for p in cfg.imaging.planes]
        self.focus_in_ee = np.asarray(cfg.robot.focus_in_ee_mm, dtype=float)
        self.vmax = np.array([j.max_speed for j in cfg.robot.joints], dtype=float)
        acc = [j.max_accel for j in cfg.robot.joints]
        self.amax = None if any(a is None for a in acc) else np.array(acc, dtype=float)
        self._axis_hist = [collections.deque(maxlen=16) for _ in self.axes]  # (t_report, position)
        self.predictor = BreathingPredictor(1.0 / s.frame_period_s) if cfg.servo.prediction == "pattern" else None
        self.max_age = [a.max_status_age_ms / 1000.0 for a in cfg.motion.axes]
        t = cfg.tracking
        self.track_params = plain.TrackParams(
            t.search_radius_px, cfg.target.min_correlation, t.max_jump_px, t.reacquire_frames
        )
        self.templates: tuple[plain.Template, ...] | None = None
        self.tracks: tuple[plain.PlaneTrack, ...] = ()
        self.robust = None  # one PlaneTracker per plane when plain.method = robust
        if t.method == "robust":
            self._load_robust()
        self.servo_state = ServoState()
        self._recent_err = collections.deque(
            maxlen=max(0, cfg.target.settle_cycles - 1)
        )  # the previous cycles' servo errors
        tc = cfg.target
        self.power_law = (
            PredictedErrorLaw(tc.limit_mm, s.frame_period_s, tc.confidence, tc.model_margin_mm)
            if tc.power_law == "predicted"
            else None
        )
        self.lateness = LateTolerance(s.late_tolerance, s.late_window_s)
        self.last_deadline_met = True
        self.latest: CycleOutcome | None = None
        self.counters = CycleCounters()
        self._seq = 0
        self._last_capture: float | None = None
        self._stale_since: float | None = None
        self._early: list | None = None  # per plane: (frame, its track, seconds spent), tracked as it came
        self._base_rot = np.eye(3)  # the last cycle's end-effector orientation (the early screen's aim offset)

    def _load_robust(self) -> None:
        """Load each plane's robust template file (clear errors name the file)."""
        from niuts_daemon.tracking import template as tm

        tpls = []
        for p in self.cfg.imaging.planes:
            t = tm.load(p.template_file)
            if t.image.shape[0] > p.height_px or t.image.shape[1] > p.width_px:
                raise tm.TemplateError(f"{p.template_file}: template {t.size} larger than plane {p.name}'s frames")
            tpls.append(t)
        self.use_templates(tpls)

    def use_templates(self, tpls) -> None:
        """Track with these robust templates (one per plane) from the next cycle on: the
        configured files at start-up, or the ones the operator built from the pre-operative clip."""
        from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams

        trackers, originals = [], []
        for t in tpls:
            params = TrackerParams(
                min_correlation=max(0.3, self.cfg.target.min_correlation - 0.2),
                r_max_px=self.cfg.tracking.search_radius_px,
                max_jump_px=self.cfg.tracking.max_jump_px,
                reacquire_frames=self.cfg.tracking.reacquire_frames,
            )
            # In the closed loop the robot moves with the target, so image positions do not follow
            # the static pre-operative path: no path prior and constant-velocity prediction here
            # (breathing-pattern prediction is done in base coordinates, by the servo).
            params = dataclasses.replace(params, predict=False)
            trackers.append(PlaneTracker(t.image, t.mask, params, None, None, entries=t.entries()))
            originals.append(plain.Template(t.image, tuple(t.roi[:2])))
        self.robust = trackers
        self._robust_templates = tuple(originals)
        self.tracks = ()

    def warm_up(self) -> None:
        """Run every pure stage once on synthetic data, so that the first real cycle does
        not pay for first-call costs (LAPACK and OpenCV initialisation) and miss its deadline."""
        rng = np.random.default_rng(0)
        for p in self.cfg.imaging.planes:
            img = rng.integers(0, 255, size=(p.height_px, p.width_px), dtype=np.uint8)
            tpl = plain.Template.from_roi(img, tuple(p.roi_px))
            plain.step(plain.start(tpl), img, tpl, self.track_params)
            plain.search_frame(img, tpl)
        tpls = tuple(
            plain.Template.from_roi(
                rng.integers(0, 255, size=(p.height_px, p.width_px), dtype=np.uint8), tuple(p.roi_px)
            )
            for p in self.cfg.imaging.planes
        )
        q = np.asarray(self.cfg.robot.home, dtype=float)
        locate(tuple(plain.start(t) for t in tpls), tpls, self.geoms, self.kin.forward(q), self.focus_in_ee, 1e9)

    # -- faults -----------------------------------------------------------------------
    async def _trip(self, kind: str, detail: str) -> None:
        """Latch a fault and turn power off now (shielded from cancellation)."""
        self.counters.faults += 1
        self._off_now(kind)
        self.supervisor.fault(kind, detail)
        self.servo_state = ServoState()  # restart from the measured position
        await asyncio.shield(self.power.safe_off())

    async def _late(self, kind: str, detail: str, gap: bool) -> None:
        """A late cycle or a late frame: power off now, and a latched fault unless it is within
        ``service.late_tolerance`` (:mod:`niuts_daemon.lateness`); then the next cycle's verdict
        is off too (its ``last_deadline_met``), and after a gap (``gap``) the servo restarts from
        the measured position."""
        if self.lateness.latches(time.monotonic()):
            await self._trip(kind, detail)
            return
        self._off_now(kind)
        self.last_deadline_met = False
        if gap:
            self.servo_state = ServoState()
        log.warning("late_withheld", kind=kind, detail=detail)

    # -- acquire ----------------------------------------------------------------------
    async def _acquire(self) -> list[Frame] | None:
        try:
            deadline = time.monotonic() + self.stale_after
            self._early = [None] * len(self.sources) if self._can_track() else None
            frames = list(
                await self._alive_wait(asyncio.gather(*(self._take(i) for i in range(len(self.sources)))), deadline)
            )
            # pair the planes: a frame older than its partner by more than the tolerance (one
            # source dropped a frame, the loop was late) is dropped and that source's next
            # frame awaited, once; only a skew that persists is a fault (in once())
            caps = [f.t_capture for f in frames]
            late = [i for i, c in enumerate(caps) if max(caps) - c > self.pair_tol]
            if late:
                self.counters.repaired += 1
                newer = await self._alive_wait(asyncio.gather(*(self._take(i) for i in late)), deadline)
                for i, f in zip(late, newer):
                    frames[i] = f
            if self._stale_since is not None:
                log.warning("frames_resumed", after_ms=round((time.monotonic() - self._stale_since) * 1e3))
                self._stale_since = None
            return frames
        except TimeoutError:
            if _being_cancelled():  # Python 3.11: a cancel racing the timeout surfaces as TimeoutError
                raise asyncio.CancelledError() from None
            if self._stale_since is None:
                self._stale_since = time.monotonic() - self.stale_after
            self.counters.stale += 1
            await self._late("stale_frames", f"no frame within {self.stale_after * 1e3:.0f} ms", gap=True)
        except FrameError as exc:
            await self._trip(exc.kind, str(exc))
        except DeviceNotConnected as exc:
            await self._trip("frame_source_lost", str(exc))
            await asyncio.sleep(self.period)  # the source is gone: do not spin
        return None

    def _can_track(self) -> bool:
        """Tracking with a template in every plane (not still waiting to take the first one)."""
        return self.controls.tracking and (
            self.robust is not None or (self.templates is not None and len(self.tracks) == len(self.sources))
        )

    def _track_one(self, i: int, f: Frame, early: list | None = None) -> plain.PlaneTrack:
        if self.robust is not None:
            tr = self.robust[i]
            o = tr.step(f.image, f.t_capture)
            return plain.PlaneTrack(o.state, o.pos, o.score, tr.last if tr.last is not None else (0.0, 0.0))
        prev = early[i][1] if early is not None and early[i] is not None else self.tracks[i]
        return plain.step(prev, f.image, self.templates[i], self.track_params)

    async def _take(self, i: int) -> Frame:
        """Plane i's next frame, tracked the moment it comes (the other plane's frame may
        still be on its way) and, while power may be on, screened alone: a plane that already
        forbids power (lost, correlation low, its own view of the error past the limit) turns
        it off at once through the trip line, before the rest of the cycle runs."""
        early = self._early
        f = await self.sources[i].next_frame()
        # not for a wait that outlived its cycle (its partner failed): that cycle has moved on
        if early is not None and early is self._early and self._can_track():
            p = time.perf_counter()
            tr = self._track_one(i, f, early)
            early[i] = (f, tr, time.perf_counter() - p)
            if self._power_may_be_on():
                tpl = (self._robust_templates if self.robust is not None else self.templates)[i]
                tc = self.cfg.target
                why = screen_plane(
                    tr.trusted,
                    tr.score,
                    tc.min_correlation,
                    plane_error(tr, tpl, self.geoms[i], self.focus_in_ee, self._offset_in_ee()) if tr.trusted else None,
                    tc.limit_mm - tc.estimate_margin_mm if self.power_law is None else self.power_law.screen_limit_mm,
                )
                if why is not None:
                    self._off_now(f"{self.cfg.imaging.planes[i].name}: {why}")
        return f

    def _offset_in_ee(self) -> np.ndarray | None:
        """The treatment spot's offset from the target, in the end-effector frame (this
        cycle's orientation once located; the last cycle's before that)."""
        off = self.controls.aim_offset_mm
        return None if off is None else self._base_rot.T @ np.asarray(off, dtype=float)

    def _check_budget(self, p_start: float) -> None:
        """At each stage's end: a cycle already past its budget will miss its deadline (the
        verdict and the latch follow at its end); while power may be on, off now."""
        if time.perf_counter() - p_start > self.budget and self._power_may_be_on():
            self._off_now("deadline_missed")

    def _power_may_be_on(self) -> bool:
        return self._last_power[1] or self._last_power[0] > 0

    def _off_now(self, why: str) -> None:
        """While power may be on: the safe state out at once through the watchdog's trip line
        (one send from this thread), ahead of the cycle's own verified write."""
        if self.watchdog is not None and self._power_may_be_on():
            self.watchdog.off_now(why)

    async def _alive_wait(self, aw, deadline: float):
        """Await ``aw`` until ``deadline`` (TimeoutError after), publishing :attr:`alive_t`
        every 10 ms meanwhile: waiting for a frame is not a hang, and the cycle watchdog, which
        reads alive_t, can then use a deadline much shorter than the stale-frame limit."""
        fut = asyncio.ensure_future(aw)
        try:
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                done, _ = await asyncio.wait({fut}, timeout=min(0.01, left))
                self.alive_t = time.monotonic()
                for hook in self.alive_hooks:
                    try:
                        hook()
                    except Exception:  # a failing bus is the cycle's to trip on, at its end
                        pass
                if done:
                    return fut.result()
        finally:
            if not fut.done():
                fut.cancel()
                try:
                    await fut
                except (asyncio.CancelledError, Exception):
                    pass

    # -- one cycle --------------------------------------------------------------------
    async def once(self) -> CycleOutcome | None:
        """Wait for the next frame(s) and run one cycle. None when no frames came."""
        frames = await self._acquire()
        if frames is None:
            return None
        t0 = time.monotonic()
        p0 = time.perf_counter()
        self._seq += 1
        stage_ms: dict[str, float] = {}
        caps = [f.t_capture for f in frames]
        stage_ms["acquire"] = (t0 - min(caps)) * 1e3
        fresh = True
        if max(caps) - min(caps) > self.pair_tol:
            await self._trip("planes_out_of_sync", f"capture skew {(max(caps) - min(caps)) * 1e3:.1f} ms")
            fresh = False
        if t0 - min(caps) > self.stale_after:
            await self._late("stale_frames", f"frame {(t0 - min(caps)) * 1e3:.0f} ms old on arrival", gap=True)
            fresh = False
        if self._last_capture is not None and min(caps) < self._last_capture:
            await self._trip("frame_error", "capture timestamps went backwards")
            fresh = False
        dt = (
            self.period
            if self._last_capture is None
            else min(max(min(caps) - self._last_capture, 0.0), 2 * self.period)
        )
        self._last_capture = min(caps)

        # track
        p1 = time.perf_counter()
        early_s = 0.0  # tracking done as the frames came, before this cycle's start
        if self._can_track():
            if self.robust is not None:
                self.templates = self._robust_templates
            tracks = []
            for i, f in enumerate(frames):
                e = self._early[i] if self._early is not None else None
                if e is not None and e[0] is f:
                    tracks.append(e[1])
                    early_s += e[2]
                else:
                    tracks.append(self._track_one(i, f))
            self.tracks = tuple(tracks)
            self._early = None
        elif self.controls.tracking:
            if self.templates is None:
                try:
                    self.templates = tuple(plain.Template.from_roi(f.image, roi) for f, roi in zip(frames, self.rois))
                except ValueError as exc:
                    await self._trip("template", str(exc))
                    self.controls.tracking = False
                else:
                    self.tracks = tuple(plain.start(t) for t in self.templates)
                    log.info("template_acquired", planes=[f.source for f in frames], rois=self.rois)
        p2 = time.perf_counter()
        stage_ms["track"] = (p2 - p1 + early_s) * 1e3
        self._check_budget(p0 - early_s)

        # locate: robot pose from the drives' own reports
        q, drives_ok, why = self._read_axes(t0)
        base_from_ee = self.kin.forward(self._q_at(min(caps), q))
        self._base_rot = base_from_ee[:3, :3]
        if self.templates is not None and self.tracks:
            est = locate(
                self.tracks,
                self.templates,
                self.geoms,
                base_from_ee,
                self.focus_in_ee,
                self.cfg.tracking.max_depth_disagreement_mm,
            )
        else:
            focus = (base_from_ee @ np.append(self.focus_in_ee, 1.0))[:3]
            est = TargetEstimate(False, None, None, focus, math.nan, math.nan, "not tracking")
        p3 = time.perf_counter()
        self._check_budget(p0 - early_s)
        stage_ms["locate"] = (p3 - p2) * 1e3

        # servo
        following = self.controls.following and drives_ok and all(a.state is DeviceState.ACTIVE for a in self.axes)
        try:
            sv = self.cfg.servo
            horizon = (t0 - min(caps)) + sv.lead_s if sv.prediction != "none" else 0.0  # frame age + command-to-motion
            predicted = None
            if self.predictor is not None:
                if est.trusted:
                    self.predictor.add(min(caps), est.target_mm)
                if est.trusted and self.predictor.ready:
                    predicted = self.predictor.predict(horizon)
            goal_velocity = None
            if sv.feed_forward:  # the predicted target velocity at the horizon, else the measured one
                ahead = self.predictor.predict(horizon + dt) if predicted is not None else None
                goal_velocity = (ahead - predicted) / dt if ahead is not None else self.servo_state.velocity
            off = self.controls.aim_offset_mm
            est = aim(est, off)  # the predictor learns the target itself; the servo aims at the spot
            if est.error_mm is not None:  # each plane's own view of the error: power is judged by the worst
                off_ee = self._offset_in_ee()
                est = dataclasses.replace(
                    est,
                    plane_errors_mm=tuple(
                        plane_error(tr, tpl, g, self.focus_in_ee, off_ee)
                        for tr, tpl, g in zip(self.tracks, self.templates, self.geoms)
                    ),
                )
            if predicted is not None and off is not None:
                predicted = np.asarray(predicted, dtype=float) + np.asarray(off, dtype=float)
            self.servo_state, cmd = servo(
                self.servo_state,
                est,
                q,
                self.kin,
                self.vmax,
                sv.gain,
                dt,
                following,
                t=min(caps),
                lead_s=horizon,
                smoothing=sv.velocity_smoothing,
                amax=self.amax,
                predicted=predicted,
                goal_velocity=goal_velocity,
            )
        except Unreachable as exc:
            await self._trip("unreachable", str(exc))
            cmd = MotionCommand(None)
        try:
            tc = self.cfg.target  # the estimate may be off by the margin: zero power that much before the limit
            if self.power_law is not None:  # the error predicted over the interval this write acts in
                self.power_law.observe(min(caps), est.error_mm)
                level = self.power_law.level(self.controls.planned_level, est)
            else:
                level = power_request(
                    self.controls.planned_level,
                    est,
                    tc.limit_mm - tc.estimate_margin_mm,
                    recent=tuple(self._recent_err),
                )
        except ValueError as exc:  # a bad plan is rejected, never clamped
            await self._trip("bad_plan", str(exc))
            level = 0.0
        self._recent_err.append(est.worst_error_mm)
        p4 = time.perf_counter()
        self._check_budget(p0 - early_s)
        stage_ms["servo"] = (p4 - p3) * 1e3

        # safety verdict: the last stage before any write
        self.supervisor.tick(t0)
        if not drives_ok:
            await self._trip("drive_fault", why)
        within_budget = (time.perf_counter() - p0 + early_s) <= self.budget
        verdict = evaluate(
            InterlockInputs(
                irradiating=self.supervisor.irradiating,
                requested_level=level,
                planes_trusted=tuple(t.trusted for t in self.tracks) if self.tracks else (),
                min_correlation=est.min_score,
                correlation_threshold=self.cfg.target.min_correlation,
                servo_error_mm=est.worst_error_mm,
                error_limit_mm=self.cfg.target.limit_mm,
                frames_fresh=fresh,
                last_deadline_met=self.last_deadline_met and within_budget,
                drives_ok=drives_ok
                and all(a.state is DeviceState.ACTIVE for a in self.axes)  # healthy and enabled
                and (self.focus is None or self.focus.state is DeviceState.ACTIVE),  # and the focus link up
                off_path_ready=self.watchdog is not None and self.watchdog.ready,
                latched_faults=tuple(self.supervisor.faults),
            )
        )
        if not verdict.enable and self._power_may_be_on():
            self._off_now(",".join(verdict.reasons))  # before the motion commands and the verified write
        p5 = time.perf_counter()
        stage_ms["safety"] = (p5 - p4) * 1e3

        # write
        if cmd.setpoint is not None:
            try:
                for axis, value in zip(self.axes, cmd.setpoint):
                    axis.command(float(value))
            except DeviceError as exc:
                await self._trip("drive_fault", str(exc))
        await self._write_power(verdict)
        if self.power_law is not None:
            self.power_law.wrote(time.monotonic(), min(caps))
        for hook in self.cycle_hooks:  # e.g. the CAN master's SYNC and heartbeat: only from a live cycle
            try:
                hook()
            except Exception as exc:
                await self._trip("drive_fault", f"end of cycle: {exc}")
        p6 = time.perf_counter()
        stage_ms["write"] = (p6 - p5) * 1e3

        cycle_s = p6 - p0 + early_s
        met = cycle_s <= self.budget
        self.counters.cycles += 1
        if not met:
            self.counters.deadline_misses += 1
            await self._late(
                "deadline_miss", f"cycle took {cycle_s * 1e3:.2f} ms > {self.budget * 1e3:.1f} ms", gap=False
            )
        self.last_deadline_met = met
        truth = next((f.truth_mm for f in frames if f.truth_mm is not None), None)
        true_err = float(np.linalg.norm(np.asarray(truth) - est.focus_mm)) if truth is not None else None
        out = CycleOutcome(
            self._seq,
            t0,
            time.monotonic(),
            stage_ms,
            cycle_s * 1e3,
            met,
            self.tracks,
            est,
            cmd,
            verdict,
            true_err,
            cmd.speed_limited,
            tuple(frames),
            tuple(float(x) for x in q),
        )
        self.latest = out
        self.alive_t = out.t_end
        if self.on_outcome is not None:
            self.on_outcome(out)
        return out

    def _read_axes(self, now: float) -> tuple[np.ndarray, bool, str]:
        q = np.empty(len(self.axes))
        ok, why = True, ""
        for i, (axis, max_age) in enumerate(zip(self.axes, self.max_age)):
            try:
                q[i], t = axis.actual()
            except DeviceError as exc:
                q[i], ok, why = math.nan, False, str(exc)
                continue
            h = self._axis_hist[i]
            if math.isfinite(q[i]) and (not h or t > h[-1][0]):
                h.append((t, float(q[i])))
            healthy, reason = axis.healthy
            if not healthy:
                ok, why = False, f"{axis.name}: {reason}"
            elif now - t > max_age:
                ok, why = False, f"{axis.name}: position report {(now - t) * 1e3:.0f} ms old"
        if not np.all(np.isfinite(q)):
            q = np.where(np.isfinite(q), q, np.asarray(self.cfg.robot.home, dtype=float))
        return q, ok, why

    def _q_at(self, t: float, q_now: np.ndarray) -> np.ndarray:
        """The joints at time t (a frame's capture), interpolated between the axes' reports:
        the probes move with the robot, so an image must be placed where the probe was when it
        was captured, not where it is when the cycle runs (at 45 mm/s, 30 ms is 1.4 mm)."""
        q = q_now.copy()
        for i, h in enumerate(self._axis_hist):
            if len(h) >= 2:
                ts = np.fromiter((s[0] for s in h), float, len(h))
                vs = np.fromiter((s[1] for s in h), float, len(h))
                q[i] = float(np.interp(t, ts, vs))
        return q

    async def _write_power(self, verdict: Verdict) -> None:
        if (
            self.watchdog_tripped is not None
            and self.watchdog_tripped.is_set()
            and (verdict.level > 0 or verdict.enable)
        ):
            verdict = Verdict(0.0, False, ("cycle_watchdog",))  # the watchdog turned power off: it stays off
        if self.watchdog is not None and self.watchdog.off_pending and (verdict.level > 0 or verdict.enable):
            verdict = Verdict(
                0.0, False, ("fast_off_pending",)
            )  # a driver asked for off; its fault is on its way to the loop
        if (verdict.level, verdict.enable) != self._last_power:  # the audit line: every change, with why
            self._last_power = (verdict.level, verdict.enable)
            log.warning("power_change", level=verdict.level, enable=verdict.enable, reasons=list(verdict.reasons))
        try:
            async with asyncio.timeout(self.cfg.hifu.write_timeout_ms / 1000.0):
                await self.power.set_output(verdict.level, verdict.enable)
        except (TimeoutError, DeviceError) as exc:
            await self._trip("power_output", str(exc) or "write timed out")
        if self.record is not None:
            self.record.power(verdict.level, verdict.enable, verdict.reasons)

    async def run(self, stop: asyncio.Event) -> None:
        """Cycle until ``stop`` is set or the task is cancelled."""
        while not stop.is_set():
            await self.once()
            if _being_cancelled():
                raise asyncio.CancelledError()


def _being_cancelled() -> bool:
    task = asyncio.current_task()
    return task is not None and task.cancelling() > 0
