"""The per-frame cycle: the only place that does device I/O between the pure stages.

    acquire (await frames) -> track -> locate -> servo -> safety verdict -> write

One cycle per frame (per frame pair with two probes). The cycle never waits for a frame
longer than ``stale_frame_periods`` frame periods: a slow or missing frame is a fault, and
power goes off. Frames that queued up while a cycle ran are dropped by the sources (only the
newest is processed), so a late cycle never causes a burst of catch-up cycles. Every stage is
timed (:class:`~niuts_daemon.timing.StageClock`); a cycle longer than its budget is a deadline
miss, counted and latched as a fault (a late cycle or a stale-frame wait within
``service.late_tolerance`` only withholds power: :mod:`niuts_daemon.lateness`). Each outcome
is published (``latest``) for the watchdog and the status readers, with the verdict as it was
*written*: a fault that latched between the verdict and the write forced the write off, and one
after it was followed by an off (:mod:`niuts_daemon.write_gate`).

**Early tracking.** With two planes, each plane's frame is tracked the moment it comes, while
the other plane's may still be in transit (:class:`EarlyTracks`), and, while power may be on,
screened alone; see :meth:`Cycle._take` for the guard that keeps a frame wait from writing
into a cycle that is not its own.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
import structlog

from drivers.base import Device, DeviceState, Frame, FrameSource, MotorAxis, PowerOutput
from niuts_daemon.absolute_plan import AbsoluteRun, check_views
from niuts_daemon.config import Config
from niuts_daemon.errors import DeviceError, DeviceNotConnected, FrameError, Unreachable
from niuts_daemon.joints import JointReading, JointReports
from niuts_daemon.lateness import LateTolerance
from niuts_daemon.plane_tracking import PlaneTracking, forecast_check, roi
from niuts_daemon.planning.registration import PlanMatch
from niuts_daemon.power_law import PredictedErrorLaw, TargetMotion, acting_error_mm, focus_path_mm, ramp
from niuts_daemon.robot.chain import image_to_ee
from niuts_daemon.robot.kinematics import Kinematics
from niuts_daemon.robot.motion import Motion
from niuts_daemon.rt import in_thread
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
from niuts_daemon.timing import STAGES, StageClock
from niuts_daemon.tracking import plain
from niuts_daemon.tracking.forecast import BreathingPredictor
from niuts_daemon.write_gate import SinceVerdict, held, is_on
from safety.interlocks import InterlockInputs, Verdict, evaluate, screen_plane
from safety.supervisor import Supervisor
from safety.watchdog import CycleWatchdog

log = structlog.get_logger("cycle")
#: a spot whose monitoring fails is checked against the planning scan again this often, s
PLAN_RECHECK_S = 1.0
#: the planning-scan check searches this far beyond the error budget, mm (so a move over it is measured)
PLAN_SEARCH_BEYOND_MM = 2.0


__all__ = ["STAGES", "Controls", "Cycle", "CycleCounters", "CycleOutcome", "EarlyTracks"]

T = TypeVar("T")

#: called after every power write with (level, enable, reasons): the treatment record's audit
PowerAudit = Callable[[float, bool, tuple[str, ...]], None]


class GuardReady(Protocol):
    """What the cycle needs of the guard process's link: whether the guard is ready."""

    @property
    def ready(self) -> bool:
        """The guard holds its own line to the output and has not tripped."""


@dataclass(frozen=True, slots=True)
class CycleOutcome:
    """What one cycle saw, decided and wrote; published for the watchdog and for status.
    ``verdict`` is what the output module was left holding (the plan's dwell counts it)."""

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
    base_from_ee: np.ndarray | None = None  # the end-effector pose at the frames' capture (places the images)
    stage_cpu_ms: dict[str, float] = field(default_factory=dict)  # the loop thread's CPU time per stage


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
    motion: Motion | None = None  # a motion outside tracking (home, jog, move, ...): stepped instead of the servo
    absolute: AbsoluteRun | None = None  # an absolute plan: stepped instead of the servo while IRRADIATING


class EarlyTracks:
    """One cycle's tracks, made plane by plane as each frame arrives (before the cycle starts).

    A slot holds (frame, its track, seconds spent, of them on the CPU). The cycle uses a slot only for the very
    frame it ends up with (:meth:`get`): after a pairing repair a plane's slot holds the newer
    frame's track. The seconds are credited to the cycle's track stage, so early work counts
    against the budget.
    """

    __slots__ = ("_slots",)

    def __init__(self, planes: int):
        self._slots: list[tuple[Frame, plain.PlaneTrack, float, float] | None] = [None] * planes

    def put(self, i: int, frame: Frame, track: plain.PlaneTrack, seconds: float, cpu_s: float = 0.0) -> None:
        """Plane ``i``'s frame and its track, made in ``seconds`` (``cpu_s`` of them on the CPU)."""
        self._slots[i] = (frame, track, seconds, cpu_s)

    def track_before(self, i: int) -> plain.PlaneTrack | None:
        """The track this cycle already made for plane ``i`` (the state to track on from), or None."""
        s = self._slots[i]
        return None if s is None else s[1]

    def get(self, i: int, frame: Frame) -> tuple[plain.PlaneTrack, float, float] | None:
        """(track, seconds, CPU seconds) when plane ``i`` was tracked early for exactly ``frame``, else None."""
        s = self._slots[i]
        return (s[1], s[2], s[3]) if s is not None and s[0] is frame else None


async def _cancelled(fut: asyncio.Future) -> None:
    """Cancel ``fut`` if it is still running and wait for it to end (whatever it raises)."""
    if not fut.done():
        fut.cancel()
        try:
            await fut
        except (asyncio.CancelledError, Exception):
            pass


class Cycle:
    """Runs the cycle over the given devices. Construct (complete), then ``await run(stop)``.

    ``watchdog`` is the cycle watchdog (power may be on only while it is ready; its trip line
    is the fast off path); ``focus`` the HIFU driver's focus link (power may be on only while
    it is active); ``on_power`` hears every power write; ``cycle_hooks`` run at the end of
    every cycle (the CAN master's SYNC), ``alive_hooks`` every 10 ms while the cycle waits for
    frames (its heartbeat). Hook sequences are kept by reference: a backend may add to them
    when it connects.
    """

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
        *,
        watchdog: CycleWatchdog | None = None,
        focus: Device | None = None,
        on_power: PowerAudit | None = None,
        cycle_hooks: Sequence[Callable[[], None]] = (),
        alive_hooks: Sequence[Callable[[], None]] = (),
    ):
        self.cfg = cfg
        self.sources = list(sources)
        self.axes = list(axes)
        self.power = power
        self.kin = kin
        self.supervisor = supervisor
        self.controls = controls
        self.on_outcome = on_outcome
        self.watchdog = watchdog
        self.focus = focus
        self.on_power = on_power
        self.cycle_hooks = cycle_hooks
        self.alive_hooks = alive_hooks
        self.guard: GuardReady | None = None  # the guard process, once spawned: power only while it is ready
        self.alive_t: float | None = None  # CLOCK_MONOTONIC of the cycle's last sign of life (for the watchdog)
        self._last_power = (0.0, False)
        self._cuts: list[str] = []  # the offs this cycle made since its verdict (niuts_daemon.write_gate)
        self.off_sent_at: float | None = None  # CLOCK_MONOTONIC of the last off sent through the trip line
        s = cfg.service
        self.period = s.frame_period_s
        self.budget = s.cycle_budget_ms / 1000.0
        self.stale_after = s.stale_frame_periods * self.period  # latches stale_frames
        self.stale_off_after = min(s.stale_off_periods * self.period, self.stale_after)  # power off, withheld
        self.pair_tol = s.pair_tolerance_ms / 1000.0
        self.geoms = tuple(
            PlaneGeom(image_to_ee(cfg, i), (p.spacing_mm[0], p.spacing_mm[1])) for i, p in enumerate(cfg.imaging.planes)
        )
        self.focus_in_ee = np.asarray(cfg.robot.focus_in_ee_mm, dtype=float)
        self.vmax = np.array([j.max_speed for j in cfg.robot.joints], dtype=float)
        acc = [j.max_accel for j in cfg.robot.joints]
        self.amax = None if any(a is None for a in acc) else np.array(acc, dtype=float)
        self.joints = JointReports(self.axes, [a.max_status_age_ms / 1000.0 for a in cfg.motion.axes], cfg.robot.home)
        self.predictor = BreathingPredictor(1.0 / s.frame_period_s) if cfg.servo.prediction == "pattern" else None
        self.tracking = PlaneTracking(cfg)
        self.servo_state = ServoState()
        # the previous cycles' servo errors (power needs the error within the limit in each)
        self._recent_err: collections.deque[float | None] = collections.deque(
            maxlen=max(0, cfg.target.settle_cycles - 1)
        )
        self._withheld: tuple[str, ...] = ()  # the power stage's reasons for no power this cycle (the verdict's)
        tc = cfg.target
        # target.power_law = "predicted": the error predicted over the interval the power acts in
        self.power_law = (
            PredictedErrorLaw(
                tc.limit_mm, s.frame_period_s, tc.confidence, tc.model_margin_mm, min_span_s=tc.uncertainty_span_s
            )
            if tc.power_law == "predicted"
            else None
        )
        self._fault_seen_t: float | None = None  # the first cycle's capture that saw a fault latched
        # the aimed point's measured velocity: power is judged on the error over the interval it acts in
        self.target_motion = TargetMotion(3.5 * self.period, min_samples=3, min_spacing_s=0.5 * self.period)
        self.lateness = LateTolerance(s.late_tolerance, s.late_window_s)  # service.late_tolerance
        self.late_replies = 0  # drives' late replies tolerated (tolerate_late), since start
        self._late_replies_read = 0  # ... as the last joints' reading saw them
        self._background: set[asyncio.Task] = set()  # e.g. a late reply's verified off, without a trip line
        self.last_deadline_met = True
        self.latest: CycleOutcome | None = None
        self.counters = CycleCounters()
        self._seq = 0
        self._last_capture: float | None = None
        self._stale_since: float | None = None
        self._early: EarlyTracks | None = None  # the current cycle's, while its frames come in
        self._capture_pose: np.ndarray | None = None  # this cycle's end-effector pose at capture
        self._frames_now: list[Frame] = []  # this cycle's frames
        # an absolute plan's check against its planning scan in the worker thread: (its future,
        # the run, the check's epoch, the checked frame's target, the spot)
        self._plan_job: tuple[Future, AbsoluteRun, int, np.ndarray | None, int] | None = None
        self._base_rot = np.eye(3)  # the last cycle's end-effector orientation (the early screen's aim offset)

    def attach_guard(self, guard: GuardReady) -> None:
        """The guard process, spawned by the service at start-up (before the first cycle): from
        then on every power write needs it ready, so a daemon it has given up on cannot undo its off."""
        self.guard = guard

    # -- templates and the servo --------------------------------------------------------
    def use_templates(self, tpls: Sequence[Any]) -> None:
        """Track with these robust templates (one per plane) from the next cycle on."""
        self.tracking.use_templates(tpls)

    @property
    def template_kind(self) -> str:
        """What the planes are tracked with: ``robust`` templates or the ``first frame``'s ROI."""
        return self.tracking.kind

    def restart_servo(self, keep_moves: bool = False) -> None:
        """Forget the servo's motion state: it restarts from the measured position (after a
        fault is acknowledged, or when following starts), and the predicted power law its
        measure of another loop's error moves. ``keep_moves`` (a fault acknowledged, following
        resumed): the moves measured before the first cycle that saw a fault latched (less two
        frame periods) are this loop's and are kept; the rest are the stopped loop's. Without it
        (following starts) none are kept."""
        self.servo_state = ServoState()
        if self.power_law is not None:
            if not keep_moves:
                self.power_law.restart()
            else:
                t = self._fault_seen_t
                self.power_law.restart(keep_before=math.inf if t is None else t - 2.0 * self.period)
        self._fault_seen_t = None

    def warm_up(self) -> None:
        """Run every pure stage once on synthetic data, so that the first real cycle does
        not pay for first-call costs (LAPACK and OpenCV initialisation) and miss its deadline."""
        rng = np.random.default_rng(0)
        for p in self.cfg.imaging.planes:
            img = rng.integers(0, 255, size=(p.height_px, p.width_px), dtype=np.uint8)
            tpl = plain.Template.from_roi(img, roi(p))
            plain.step(plain.start(tpl), img, tpl, self.tracking.params)
            plain.search_frame(img, tpl)
        tpls = tuple(
            plain.Template.from_roi(rng.integers(0, 255, size=(p.height_px, p.width_px), dtype=np.uint8), roi(p))
            for p in self.cfg.imaging.planes
        )
        q = np.asarray(self.cfg.robot.home, dtype=float)
        locate(tuple(plain.start(t) for t in tpls), tpls, self.geoms, self.kin.forward(q), self.focus_in_ee, 1e9)

    # -- faults and the fast off path ---------------------------------------------------
    async def _trip(self, kind: str, detail: str) -> None:
        """Latch a fault and turn power off now (shielded from cancellation)."""
        self.counters.faults += 1
        self._off_now(kind)
        self._cut(kind)
        self.supervisor.fault(kind, detail)
        self.servo_state = ServoState()  # restart from the measured position
        await asyncio.shield(self.power.safe_off())

    def _power_may_be_on(self) -> bool:
        return self._last_power[1] or self._last_power[0] > 0

    def _off_now(self, why: str) -> bool:
        """While power may be on: the safe state out at once through the watchdog's trip line
        (one send from this thread), ahead of the cycle's own verified write. True when it
        went out (False: no power, or no line of its own)."""
        if self.watchdog is not None and self._power_may_be_on() and self.watchdog.off_now(why):
            self._cut(why)
            self.off_sent_at = time.monotonic()
            if self.power_law is not None:  # the last write was in force until now
                self.power_law.ended(self.off_sent_at)
            return True
        return False

    def _cut(self, why: str) -> None:
        """Power was turned off after this cycle's verdict: what it writes and publishes is off."""
        if why not in self._cuts:
            self._cuts.append(why)

    def _check_budget(self, clock: StageClock) -> None:
        """At a stage's end: a cycle already past its budget will miss its deadline (the
        verdict and the latch follow at its end); while power may be on, off now."""
        if clock.over(self.budget) and self._power_may_be_on():
            self._off_now("deadline_missed")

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

    def tolerate_late(self, kind: str, detail: str) -> bool:
        """A driver's late reply (on the loop, between the cycle's awaits): within
        ``service.late_tolerance`` (the same window as the late cycles and frames) power goes
        off now through the trip line and this cycle's write is off (its cut); the verdicts
        stay off while the axis is in doubt (``drive_reply_late``). True then; False when it
        must latch: the driver faults the axis, which latches ``drive_fault``."""
        if self.lateness.latches(time.monotonic()):
            return False
        self.late_replies += 1  # a doubt after this cycle's joints' reading is one too (the verdict compares)
        if not self._off_now(kind) and self._power_may_be_on():  # no trip line of its own: the verified off
            self._in_background(self.power.safe_off(), "power off (late reply)")
        self._cut(kind)
        log.warning("late_withheld", kind=kind, detail=detail)
        return True

    # -- acquire ------------------------------------------------------------------------
    async def _acquire(self) -> list[Frame] | None:
        """Every plane's next frame, paired by capture time; None (and a fault) when none came."""
        try:
            deadline = (  # stale_after from the last frames' arrival, not this wait's start (after a stale wait: now)
                self.latest.t_start + self.stale_after
                if self.latest is not None and self.latest.t_start + self.stale_after > time.monotonic()
                else time.monotonic() + self.stale_after
            )
            self._early = EarlyTracks(len(self.sources)) if self._can_track() else None
            # power goes off at stale_off_after from the last frames (withheld: fresh frames bring it
            # back), the fault latches at stale_after: a late frame pauses the beam, a lost stream stops it
            off_at = (
                self.latest.t_start + self.stale_off_after
                if self.latest is not None and self.stale_off_after < self.stale_after
                else None
            )
            frames = list(
                await self._alive_wait(
                    asyncio.gather(*(self._take(i) for i in range(len(self.sources)))), deadline, off_at
                )
            )
            # pair the planes: a frame older than its partner by more than the tolerance (one
            # source dropped a frame, the loop was late) is dropped and that source's next
            # frame awaited, once; only a skew that persists is a fault (_check_frames)
            caps = [f.t_capture for f in frames]
            late = [i for i, c in enumerate(caps) if max(caps) - c > self.pair_tol]
            if late:
                self.counters.repaired += 1
                newer = await self._alive_wait(asyncio.gather(*(self._take(i) for i in late)), deadline)
                for i, f in zip(late, newer, strict=True):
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
        except DeviceError as exc:  # any other device error of a source: a fault, never a dead cycle
            await self._trip("frame_source_error", str(exc))
            await asyncio.sleep(self.period)
        return None

    def _can_track(self) -> bool:
        """Tracking with a template in every plane (not still waiting to take the first one)."""
        return self.controls.tracking and self.tracking.ready

    async def _take(self, i: int) -> Frame:
        """Plane i's next frame, tracked the moment it comes (the other plane's frame may
        still be on its way) and, while power may be on, screened alone: a plane that already
        forbids power (lost, correlation low, its own view of the error past the limit) turns
        it off at once through the trip line, before the rest of the cycle runs.

        The concurrency guard: this wait belongs to the :class:`EarlyTracks` that was current
        when it began (``mine``). It tracks only if that is still the cycle's current one when
        the frame comes, and tracking is still on. A wait that outlived its cycle (its partner
        timed out, the cycle moved on and made a new EarlyTracks, or none) must not advance a
        tracker into the next cycle's state, nor screen with stale geometry."""
        mine = self._early
        f = await self.sources[i].next_frame()
        if mine is None or mine is not self._early or not self._can_track():
            return f
        p, c = time.perf_counter(), time.thread_time()
        tr = self.tracking.track(i, f, mine.track_before(i))
        mine.put(i, f, tr, time.perf_counter() - p, time.thread_time() - c)
        self._beat()
        if self._power_may_be_on():
            why = self._screen(i, tr)
            if why is not None:
                self._off_now(f"{self.cfg.imaging.planes[i].name}: {why}")
        return f

    def _screen(self, i: int, tr: plain.PlaneTrack) -> str | None:
        """Plane i's track judged alone: the reason it already forbids power, or None."""
        tpl = self.tracking.template(i)
        tc = self.cfg.target
        return screen_plane(
            tr.trusted,
            tr.score,
            tc.min_correlation,
            plane_error(tr, tpl, self.geoms[i], self.focus_in_ee, self._offset_in_ee()) if tr.trusted else None,
            tc.limit_mm - tc.estimate_margin_mm if self.power_law is None else self.power_law.screen_limit_mm,
        )

    def _offset_in_ee(self) -> np.ndarray | None:
        """The treatment spot's offset from the target, in the end-effector frame (this
        cycle's orientation once located; the last cycle's before that): a relative plan's
        spot, or a running absolute plan's spot from the target's reference."""
        run = self.controls.absolute
        off = run.offset_mm if run is not None and run.stepping else self.controls.aim_offset_mm
        return None if off is None else self._base_rot.T @ np.asarray(off, dtype=float)

    def _beat(self) -> None:
        """The alive hooks (the CAN master's heartbeat, which each hook rate-limits to its own
        period): every 10 ms while the cycle waits for frames, and between a cycle's stages. A
        cycle at work is not a hung one: tracking two planes, one lost and searched over the
        whole frame, takes 10-16 ms of CPU, and with the frame's wait before it the drives'
        heartbeat consumers (30 ms) stopped the axes on their own while the cycle was within its
        budget (the EMCY 0x8130 of ``bench/treatment.py`` at 30 frames/s). A cycle that hangs in a
        stage still sends nothing, and the drives stop."""
        for hook in self.alive_hooks:
            try:
                hook()
            except Exception:  # a failing bus is the cycle's to trip on, at its end
                pass

    async def _alive_wait(self, aw: Awaitable[T], deadline: float, off_at: float | None = None) -> T:
        """Await ``aw`` until ``deadline`` (TimeoutError after), publishing :attr:`alive_t`
        every 10 ms meanwhile: waiting for a frame is not a hang, and the cycle watchdog, which
        reads alive_t, can then use a deadline much shorter than the stale-frame limit. At
        ``off_at`` (still waiting) power goes off through the trip line: frames are late."""
        fut = asyncio.ensure_future(aw)
        try:
            while True:
                now = time.monotonic()
                left = deadline - now
                if left <= 0:
                    raise TimeoutError
                if off_at is not None and now >= off_at:
                    off_at = None
                    if self._power_may_be_on():
                        self._off_now("frames_stale")
                        log.warning("frames_late_power_off", limit_ms=round(self.stale_off_after * 1e3, 1))
                step = min(0.01, left) if off_at is None else max(min(0.01, left, off_at - now), 0.0005)
                done, _ = await asyncio.wait({fut}, timeout=step)
                self.alive_t = time.monotonic()
                self._beat()
                if done:
                    return fut.result()
        finally:
            await _cancelled(fut)

    def _in_background(self, coro, name: str) -> None:
        """``coro`` as a task the cycle holds until it ends (the loop keeps only weak ones)."""
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    async def _beating(self, aw: Awaitable[T]) -> T:
        """Await ``aw``, the alive hooks every 5 ms meanwhile (the verified power write: four
        round trips to the output module, whose answers the cycle waits for, not a hang; a
        module slow by 30 ms let the drives' heartbeat consumers stop the axes, EMCY 0x8130,
        twice in a 10-minute treatment at 30 frames/s). Its own timeout bounds the wait."""
        fut = asyncio.ensure_future(aw)
        try:
            while True:
                done, _ = await asyncio.wait({fut}, timeout=0.005)
                self._beat()
                if done:
                    return fut.result()
        finally:
            await _cancelled(fut)

    # -- one cycle ----------------------------------------------------------------------
    async def once(self) -> CycleOutcome | None:
        """Wait for the next frame(s) and run one cycle. None when no frames came."""
        frames = await self._acquire()
        if frames is None:
            return None
        clock = StageClock()
        self._seq += 1
        t_cap = min(f.t_capture for f in frames)
        clock.ms["acquire"] = (clock.t0 - t_cap) * 1e3
        fresh, dt = await self._check_frames(frames, clock.t0)
        with clock.stage("track"):
            early_s, early_cpu_s = await self._track(frames)
        clock.credit("track", early_s, early_cpu_s)
        self._beat()
        self._check_budget(clock)
        with clock.stage("locate"):
            joints, est = self._locate(t_cap, clock.t0)
        self._check_budget(clock)
        with clock.stage("servo"):
            run = self.controls.absolute
            if run is not None and not run.finished and self.supervisor.irradiating:
                est, cmd, planned = await self._absolute(run, est, joints, fresh, clock.t0)
            else:
                if run is not None:
                    run.pause()  # not irradiating (or done): its motion ends, the axes hold
                est, cmd = await self._servo(est, joints, t_cap, clock.t0 - t_cap, dt)
                planned = self.controls.planned_level if run is None else 0.0  # an absolute plan's power is its own
            level = await self._power_level(est, t_cap, planned, joints, cmd, clock.t0)
        self._beat()
        self._check_budget(clock)
        with clock.stage("safety"):
            verdict = await self._judge(clock, level, est, joints, fresh)
        with clock.stage("write"):
            written = await self._write(cmd, verdict, t_cap)
        return await self._finish(clock, frames, est, cmd, written, joints)

    async def _check_frames(self, frames: list[Frame], t0: float) -> tuple[bool, float]:
        """The frames' own health: paired, fresh, in time order (each failure latches a fault).
        Returns (fresh, seconds since the last cycle's capture, for the servo)."""
        caps = [f.t_capture for f in frames]
        fresh = True
        if max(caps) - min(caps) > self.pair_tol:
            await self._trip("planes_out_of_sync", f"capture skew {(max(caps) - min(caps)) * 1e3:.1f} ms")
            fresh = False
        if t0 - min(caps) > self.stale_after:
            await self._late("stale_frames", f"frame {(t0 - min(caps)) * 1e3:.0f} ms old on arrival", gap=True)
            fresh = False
        elif t0 - min(caps) > self.stale_off_after:  # late, not lost: this cycle's verdict is off, nothing latches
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
        return fresh, dt

    async def _track(self, frames: list[Frame]) -> tuple[float, float]:
        """Track every plane (using the early tracks made for these very frames), or cut the
        first-frame templates. Returns the seconds of early tracking used, and of them on the CPU."""
        early_s = early_cpu_s = 0.0
        self._frames_now = frames  # an absolute plan's check against its planning scan reads them
        if self._can_track():
            tracks = []
            for i, f in enumerate(frames):
                e = self._early.get(i, f) if self._early is not None else None
                if e is not None:
                    tracks.append(e[0])
                    early_s += e[1]
                    early_cpu_s += e[2]
                else:
                    tracks.append(self.tracking.track(i, f))
            self.tracking.commit(tracks)
            self._early = None
        elif self.controls.tracking and self.tracking.templates is None:
            try:
                self.tracking.cut(frames)
            except ValueError as exc:
                await self._trip("template", str(exc))
                self.controls.tracking = False
            else:
                log.info("template_acquired", planes=[f.source for f in frames], rois=self.tracking.rois)
        return early_s, early_cpu_s

    def _locate(self, t_cap: float, t0: float) -> tuple[JointReading, TargetEstimate]:
        """The robot pose at the frames' capture (from the drives' own reports) and the target."""
        joints = self.joints.read(t0)
        self._late_replies_read = self.late_replies  # the late replies these reports had seen
        base_from_ee = self.kin.forward(self.joints.at(t_cap, joints.q))
        self._base_rot = base_from_ee[:3, :3]
        self._capture_pose = base_from_ee  # published with the outcome: it places the images
        trk = self.tracking
        if trk.templates is not None and trk.tracks:
            est = locate(
                trk.tracks,
                trk.templates,
                self.geoms,
                base_from_ee,
                self.focus_in_ee,
                self.cfg.tracking.max_depth_disagreement_mm,
            )
        else:
            focus = (base_from_ee @ np.append(self.focus_in_ee, 1.0))[:3]
            est = TargetEstimate(False, None, None, focus, math.nan, math.nan, "not tracking")
        return joints, est

    async def _servo(
        self, est: TargetEstimate, joints: JointReading, t_cap: float, age_s: float, dt: float
    ) -> tuple[TargetEstimate, MotionCommand]:
        """Aim at the treatment spot, predict across the latency, and step the servo. Returns the
        aimed estimate (with each plane's own view of the error) and the motion command."""
        motion = self.controls.motion
        if motion is not None and not motion.finished:  # the operator's motion, through the servo's setpoint path
            return est, await self._motion(motion, joints, t_cap + age_s)
        following = self.controls.following and joints.ok and all(a.state is DeviceState.ACTIVE for a in self.axes)
        try:
            sv = self.cfg.servo
            horizon = age_s + sv.lead_s if sv.prediction != "none" else 0.0  # frame age + command-to-motion
            predicted = None
            est = forecast_check(self.predictor, t_cap, est, self.cfg.tracking.max_forecast_disagreement_mm)
            if self.predictor is not None:
                if est.trusted and est.target_mm is not None:  # a trusted estimate has its target
                    self.predictor.add(t_cap, est.target_mm)
                if est.trusted and self.predictor.ready:
                    predicted = self.predictor.predict(horizon)
            goal_velocity = None
            if sv.feed_forward:  # the predicted target velocity at the horizon, else the measured one
                pr = self.predictor  # a prediction only comes from the predictor
                ahead = pr.predict(horizon + dt) if predicted is not None and pr is not None else None
                goal_velocity = (ahead - predicted) / dt if ahead is not None else self.servo_state.velocity
            off = self.controls.aim_offset_mm
            est = aim(est, off)  # the predictor learns the target itself; the servo aims at the spot
            if est.error_mm is not None:  # each plane's own view of the error: power is judged by the worst
                off_ee = self._offset_in_ee()
                est = dataclasses.replace(
                    est,
                    plane_errors_mm=tuple(
                        plane_error(tr, tpl, g, self.focus_in_ee, off_ee)
                        for tr, tpl, g in zip(
                            self.tracking.tracks, self.tracking.templates or (), self.geoms, strict=False
                        )
                    ),
                )
            if predicted is not None and off is not None:
                predicted = np.asarray(predicted, dtype=float) + np.asarray(off, dtype=float)
            self.servo_state, cmd = servo(
                self.servo_state,
                est,
                joints.q,
                self.kin,
                self.vmax,
                sv.gain,
                dt,
                following,
                t=t_cap,
                lead_s=horizon,
                smoothing=sv.velocity_smoothing,
                amax=self.amax,
                predicted=predicted,
                goal_velocity=goal_velocity,
            )
        except Unreachable as exc:
            await self._trip("unreachable", str(exc))
            cmd = MotionCommand(None)
        return est, cmd

    async def _absolute(
        self, run: AbsoluteRun, est: TargetEstimate, joints: JointReading, fresh: bool, now: float
    ) -> tuple[TargetEstimate, MotionCommand, float]:
        """One step of an absolute plan (:mod:`niuts_daemon.absolute_plan`): the image
        monitoring, the executor's command (it learns what the last cycle wrote), the robot to
        the spot through the motion path (then holding it), and the estimate judged for power
        (the spot's pose error, each plane's view of it). Returns (estimate, command, the level
        the executor requests: the power law and the verdict still decide)."""
        tc = self.cfg.target
        tracks = self.tracking.tracks
        if run.volume is not None:
            self._check_planning(run, est, fresh, now)
        ok = run.monitor(
            fresh,
            tuple(t.trusted for t in tracks) if self.controls.tracking else (),
            est.min_score,
            tc.min_correlation,
            est.target_mm if est.trusted else None,
            tc.limit_mm - tc.estimate_margin_mm,
        )
        last = self.latest  # the last cycle's verdict as written: what the output held since, until
        on = last is not None and is_on(last.verdict)  # an off through the trip line, if one went out since
        cut = self.off_sent_at
        on_s = cut - last.t_end if on and last is not None and cut is not None and cut > last.t_end else None
        cmd = run.step(now, est.focus_mm, ok, on, last.verdict.level if last is not None and on else 0.0, on_s)
        if run.recut and self.tracking.robust is None:  # the spot's own reference: the next frames' ROI
            run.recut = False
            self.tracking.templates, self.tracking.tracks = None, ()
            log.info("plan_reference", plan=run.name, spot=cmd.spot)
        mc = MotionCommand(None)
        try:
            motion = run.motion_for(cmd, joints.q)
        except Unreachable as exc:
            run.abort(f"spot {cmd.spot}: {exc}")
            await self._trip("unreachable", f"plan {run.name!r}: spot {cmd.spot}: {exc}")
            motion = None
        level = cmd.level
        if motion is not None and not motion.finished:
            mc = await self._motion(motion, joints, now)
            level = 0.0  # no power before the spot's motion has reached its goal
        elif motion is not None and motion.phase == "done":  # there: hold the spot's joints
            if joints.ok and all(a.state is DeviceState.ACTIVE for a in self.axes):
                mc = MotionCommand(motion.traj.goal.copy())
        errs: tuple[float | None, ...] = ()
        if tracks and self.tracking.templates is not None:
            off_ee = self._offset_in_ee()
            errs = tuple(
                plane_error(tr, tpl, g, self.focus_in_ee, off_ee) if tr.trusted and off_ee is not None else None
                for tr, tpl, g in zip(tracks, self.tracking.templates, self.geoms, strict=False)
            )
        return run.aimed(est, errs), mc, level

    def _check_planning(self, run: AbsoluteRun, est: TargetEstimate, fresh: bool, now: float) -> None:
        """This spot against the plan's planning scan (:mod:`niuts_daemon.planning.registration`):
        each plane's ROI in this cycle's frame, placed by the robot's pose at the frames'
        capture, made when the spot has settled and again every ``PLAN_RECHECK_S`` while its
        monitoring fails (so that the status says where the tissue is now). The check (about
        1.3 ms a plane on this project's 2-core machine) runs in a worker thread, off the
        cycle's deadline; a later cycle applies its result, with this frame's target as the
        spot's reference, unless the spot's check was reset meanwhile."""
        job = self._plan_job
        if job is not None and job[0].done():
            self._plan_job = None
            fut, job_run, epoch, target, spot = job
            try:
                m = fut.result()
            except Exception as exc:  # noqa: BLE001 - check_views catches its own; this is the pool's
                m = PlanMatch(math.nan, None, f"the check could not be made: {type(exc).__name__}: {exc}")
            if job_run is run and run.apply_planning(m, target, epoch):
                log.info(
                    "planning_scan_check",
                    plan=run.name,
                    spot=spot,
                    score=None if not math.isfinite(m.score) else round(m.score, 3),
                    moved_mm=None if m.displacement_mm is None else [round(float(v), 3) for v in m.displacement_mm],
                    why=m.why,
                )
        due = run.plan_check_pending or (run.waiting_at_spot and now - run.plan_checked_t >= PLAN_RECHECK_S)
        if (
            self._plan_job is not None
            or not due
            or run.volume is None
            or not fresh
            or not est.trusted  # its target is the spot's reference: a check without one would be made again
            or est.target_mm is None
            or self.tracking.templates is None
            or self._capture_pose is None
        ):
            return
        run.plan_check_pending = False
        run.plan_checked_t = now
        tc = self.cfg.target
        views = []
        for f, box, g in zip(self._frames_now, self.tracking.rois, self.geoms, strict=True):
            p2b = self._capture_pose @ g.ee_from_image @ np.diag([g.spacing[0], g.spacing[1], 1.0, 1.0])
            # the thread reads its own copy: a grabber may hand out the next frame in the same buffer
            views.append((np.array(f.image, copy=True), box, p2b, g.spacing))
        budget = tc.limit_mm - tc.estimate_margin_mm
        target = np.asarray(est.target_mm, dtype=float).copy()
        # OpenCV and numpy release the GIL for most of the check
        fut = in_thread(
            "planning-scan-check",
            check_views,
            run.volume,
            views,
            budget + PLAN_SEARCH_BEYOND_MM,
            tc.planning_min_correlation,
            budget,
        )
        self._plan_job = (fut, run, run.check_epoch, target, run.executor.spot)

    async def _motion(self, motion: Motion, joints: JointReading, now: float) -> MotionCommand:
        """One step of an operator's motion: its setpoints for now, checked like the servo's. A
        latched fault, a drive not fit to move, a setpoint out of range or a timeout ends it (the
        axes hold where they are: nothing more is sent); the last two latch a fault."""
        if self.supervisor.faults:
            motion.end("failed", f"fault latched: {', '.join(sorted(self.supervisor.faults))}")
            return MotionCommand(None)
        if not joints.ok or not all(a.state is DeviceState.ACTIVE for a in self.axes):
            motion.end("failed", f"the drives are not fit to move: {joints.why or 'a drive is not enabled'}")
            return MotionCommand(None)
        try:
            setpoint, timeout = motion.step(now, joints.q)
            if setpoint is not None:
                self.kin.check(setpoint)
        except Unreachable as exc:
            motion.end("failed", str(exc))
            await self._trip("unreachable", f"{motion.kind}: {exc}")
            return MotionCommand(None)
        if timeout is not None:
            await self._trip("motion_timeout", timeout)
        return MotionCommand(setpoint)

    async def _power_level(
        self,
        est: TargetEstimate,
        t_cap: float,
        planned: float,
        joints: JointReading | None,
        cmd: MotionCommand | None,
        t0: float,
    ) -> float:
        """The power law's level for this cycle from the ``planned`` level (0 for a bad plan,
        which latches): the margin law, or with ``target.power_law = "predicted"`` the error
        predicted over the interval this write acts in (the estimate of the frames captured at
        ``t_cap``). With ``target.acting_error`` (the default), either law's level is also capped
        by the error over the interval the power acts in as the cycle knows it
        (:meth:`_acting_error`), ramped as the margin law is: to zero ``target.model_margin_mm``
        before the limit (what it cannot see: the forecast's miss, a bias of the tracking or the
        calibration); no power while that is unknown or too large."""
        tc = self.cfg.target
        acting = self._acting_error(est, t_cap, t0, joints, cmd) if tc.acting_error else None
        withheld: list[str] = []  # why a planned level became no power: the verdict names it
        try:
            if self.power_law is not None:  # the error predicted over the interval this write acts in
                if self.supervisor.faults and self._fault_seen_t is None:
                    self._fault_seen_t = t_cap  # moves from here on measure a loop a fault stopped
                self.power_law.observe(t_cap, est.error_mm)
                level = self.power_law.level(planned, est)
                if planned > 0 and level == 0.0:
                    bound = self.power_law.bound_mm(est)
                    known = bound is not None and math.isfinite(bound)
                    withheld.append("error_bound_over_limit" if known else "error_bound_unknown")
            else:  # the estimate may be off by the margin: zero power that much before the limit
                level = power_request(planned, est, tc.limit_mm - tc.estimate_margin_mm, recent=tuple(self._recent_err))
                if planned > 0 and level == 0.0:
                    e = est.worst_error_mm
                    known = e is not None and math.isfinite(e) and None not in self._recent_err
                    withheld.append("servo_error_near_limit" if known else "servo_error_unknown")
            if tc.acting_error:  # zero model_margin_mm before the limit, full up to half of that
                capped = ramp(planned, acting, tc.limit_mm - tc.model_margin_mm)
                if planned > 0 and capped == 0.0:
                    known = acting is not None and math.isfinite(acting)
                    withheld.append("acting_error_over_limit" if known else "acting_error_unknown")
                level = min(level, capped)
        except ValueError as exc:  # a bad plan is rejected, never clamped
            await self._trip("bad_plan", str(exc))
            level = 0.0
        self._withheld = tuple(withheld)
        self._recent_err.append(est.worst_error_mm)
        return level

    def _acting_error(
        self, est: TargetEstimate, t_cap: float, t0: float, joints: JointReading | None, cmd: MotionCommand | None
    ) -> float | None:
        """The error over the interval the power written now can act in: from the write until
        the stale-frame off (``stale_off_after`` from this cycle's frames, ``t0``), when no later
        write replaces it. The aimed target is carried along the breathing forecast (or, before
        the forecast has its pattern, along its measured velocity); the focus goes from where the
        drives report it now to this cycle's setpoint over a period, and stays
        (:func:`niuts_daemon.power_law.acting_error_mm`). None while it cannot be told: no
        trusted estimate, no velocity yet, no joint reading."""
        # the aimed point: the focus plus its error (the tracked target, a relative spot on it,
        # or an absolute plan's spot)
        aimed = None if est.error_mm is None else np.asarray(est.focus_mm, float) + np.asarray(est.error_mm, float)
        self.target_motion.add(t_cap, aimed if est.trusted else None)
        if aimed is None or not est.trusted or joints is None:
            return None
        try:
            now_pose = self.kin.forward(joints.q)
            end_pose = self.kin.forward(cmd.setpoint) if cmd is not None and cmd.setpoint is not None else now_pose
        except Exception:  # a pose the model cannot place is no power
            return None
        t_write = time.monotonic()
        ts = np.linspace(t_write, max(t_write, t0 + self.stale_off_after), 6)
        moves = None
        pr = self.predictor
        if pr is not None and pr.ready and pr.t and pr.t[-1] == t_cap:  # the forecast from this very frame
            ahead = pr.predict_path(ts - t_cap)
            moves = None if ahead is None else ahead - pr.p[-1][None, :]
        if moves is None:
            v = self.target_motion.velocity()
            if v is None:
                return None
            moves = (ts - t_cap)[:, None] * v[None, :]
        f = np.append(self.focus_in_ee, 1.0)
        focus = focus_path_mm(ts, (now_pose @ f)[:3], t_write, (end_pose @ f)[:3], self.period)
        return acting_error_mm(aimed[None, :] + moves, focus)

    async def _judge(
        self, clock: StageClock, level: float, est: TargetEstimate, joints: JointReading, fresh: bool
    ) -> Verdict:
        """The safety verdict, the last stage before any write; off now when it forbids power."""
        self.supervisor.tick(clock.t0)
        if not joints.ok:
            await self._trip("drive_fault", joints.why)
        within_budget = not clock.over(self.budget)
        verdict = evaluate(
            InterlockInputs(
                irradiating=self.supervisor.irradiating,
                requested_level=level,
                planes_trusted=tuple(t.trusted for t in self.tracking.tracks) if self.tracking.tracks else (),
                min_correlation=est.min_score,
                correlation_threshold=self.cfg.target.min_correlation,
                servo_error_mm=est.worst_error_mm,
                error_limit_mm=self.cfg.target.limit_mm,
                frames_fresh=fresh,
                last_deadline_met=self.last_deadline_met and within_budget,
                drives_ok=joints.ok
                and all(a.state is DeviceState.ACTIVE for a in self.axes)  # healthy and enabled
                and (self.focus is None or self.focus.state is DeviceState.ACTIVE),  # and the focus link up
                # in doubt now, or a late reply tolerated since the joints were read (in doubt then, maybe not now)
                drives_in_doubt=any(a.in_doubt for a in self.axes) or self.late_replies != self._late_replies_read,
                off_path_ready=self.watchdog is not None
                and self.watchdog.ready
                and (self.guard is None or self.guard.ready),
                latched_faults=tuple(self.supervisor.faults),
                withheld=self._withheld,
            )
        )
        self._cuts = []  # from here to the publication: what forces this cycle's write off
        if not verdict.enable and self._power_may_be_on():
            self._off_now(",".join(verdict.reasons))  # before the motion commands and the verified write
        return verdict

    async def _write(self, cmd: MotionCommand, verdict: Verdict, t_cap: float) -> Verdict:
        """The motion setpoints, the verified power write (timed for the predicted power law,
        from the capture ``t_cap`` of this cycle's frames), then the end-of-cycle hooks.
        Returns the verdict as written (off when a fault latched on the way)."""
        if cmd.setpoint is not None:
            for axis, value in zip(self.axes, cmd.setpoint, strict=True):
                try:
                    axis.command(float(value))
                except Exception as exc:  # any error of a driver is a drive fault, never a dead cycle
                    await self._trip(
                        "drive_fault", str(exc) if isinstance(exc, DeviceError) else f"{axis.name}: {exc!r}"
                    )
                    break
        written = await self._write_power(verdict)
        if self.power_law is not None:
            self.power_law.wrote(time.monotonic(), t_cap)
        for hook in self.cycle_hooks:  # e.g. the CAN master's SYNC and heartbeat: only from a live cycle
            try:
                hook()
            except Exception as exc:
                await self._trip("drive_fault", f"end of cycle: {exc}")
        return self._published(written)

    def _since_verdict(self) -> SinceVerdict:
        wd = self.watchdog
        return SinceVerdict(
            cuts=tuple(self._cuts),
            watchdog_tripped=wd is not None and wd.tripped.is_set(),
            off_pending=wd is not None and wd.off_pending,
            guard_ready=self.guard is None or self.guard.ready,
            irradiating=self.supervisor.irradiating,
            faults=tuple(self.supervisor.faults),
            devices_active=all(a.state is DeviceState.ACTIVE for a in self.axes)
            and (self.focus is None or self.focus.state is DeviceState.ACTIVE),
        )

    def _published(self, written: Verdict) -> Verdict:
        """After the write: an off the cycle made since (a hook's trip, a deadline miss) is what
        the module holds now, so that is what is published, and the audit hears it."""
        if not is_on(written) or not self._cuts:
            return written
        off = Verdict(0.0, False, tuple(self._cuts))
        if self.on_power is not None:
            self.on_power(off.level, off.enable, off.reasons)
        return off

    async def _finish(
        self,
        clock: StageClock,
        frames: list[Frame],
        est: TargetEstimate,
        cmd: MotionCommand,
        verdict: Verdict,
        joints: JointReading,
    ) -> CycleOutcome:
        """Judge the deadline (a miss latches), then publish the outcome."""
        cycle_s = clock.elapsed_s()
        met = cycle_s <= self.budget
        self.counters.cycles += 1
        if not met:
            self.counters.deadline_misses += 1
            await self._late(
                "deadline_miss", f"cycle took {cycle_s * 1e3:.2f} ms > {self.budget * 1e3:.1f} ms", gap=False
            )
        self.last_deadline_met = met
        verdict = self._published(verdict)  # a miss turned it off: published as off
        truth = next((f.truth_mm for f in frames if f.truth_mm is not None), None)
        true_err = float(np.linalg.norm(np.asarray(truth) - est.focus_mm)) if truth is not None else None
        out = CycleOutcome(
            self._seq,
            clock.t0,
            time.monotonic(),
            clock.ms,
            cycle_s * 1e3,
            met,
            self.tracking.tracks,
            est,
            cmd,
            verdict,
            true_err,
            cmd.speed_limited,
            tuple(frames),
            tuple(float(x) for x in joints.q),
            self._capture_pose,
            clock.cpu_ms,
        )
        self.latest = out
        self.alive_t = out.t_end
        if self.on_outcome is not None:
            self.on_outcome(out)
        return out

    async def _write_power(self, verdict: Verdict) -> Verdict:
        """The verified write of ``verdict``, unless something since forbids it (the watchdog
        or the guard tripped, a driver's off on its way, a fault latched: write_gate.held);
        returns what the module holds after it."""
        verdict = held(verdict, self._since_verdict())
        if (verdict.level, verdict.enable) != self._last_power:  # the audit line: every change, with why
            self._last_power = (verdict.level, verdict.enable)
            log.warning("power_change", level=verdict.level, enable=verdict.enable, reasons=list(verdict.reasons))
        try:
            async with asyncio.timeout(self.cfg.hifu.write_timeout_ms / 1000.0):
                await self._beating(self.power.set_output(verdict.level, verdict.enable))
        except Exception as exc:  # TimeoutError, a DeviceError, or a driver's bug: a fault, never a dead cycle
            why = str(exc) if isinstance(exc, (DeviceError, TimeoutError)) else f"{self.power.name}: {exc!r}"
            await self._trip("power_output", why or "write timed out")
            off = held(verdict, self._since_verdict())  # the trip's safe off is what the module holds
            if self.on_power is not None:
                self.on_power(off.level, off.enable, off.reasons)
            return off
        if self.on_power is not None:
            self.on_power(verdict.level, verdict.enable, verdict.reasons)
        after = held(verdict, self._since_verdict())
        if after is not verdict:  # a fault latched while the write was in flight (a handler ran): off again
            self._off_now(",".join(after.reasons))
            await asyncio.shield(self.power.safe_off())
            if self.on_power is not None:
                self.on_power(after.level, after.enable, after.reasons)
        return after

    async def run(self, stop: asyncio.Event) -> None:
        """Cycle until ``stop`` is set or the task is cancelled."""
        while not stop.is_set():
            await self.once()
            if _being_cancelled():
                raise asyncio.CancelledError()


def _being_cancelled() -> bool:
    task = asyncio.current_task()
    return task is not None and task.cancelling() > 0
