"""The power law on the predicted error: HIFU power decided on where the error will be while
the power acts, with the estimate's own uncertainty measured as it runs.

The margin law (:func:`niuts_daemon.stages.power_request`) judges the error measured in the
frame, takes the worst of the last cycles and subtracts a fixed margin. But the power written
now acts from the write until the next write, while the frame was captured a latency ago: the
error that matters is the error over that interval. This law (``target.power_law =
"predicted"``):

* takes the interval the power will act in, from the frame's capture: ``h = h0 + I``, the
  frame's age at the write (its median over the recent cycles) plus how long a write stays in
  force (the p99, at least one frame period): from the write to the next write, or to the off
  the cycle sent through its trip line before it (:meth:`ended`: late frames, a late cycle, a
  plane's early screen). The write-to-write interval alone took the long gaps that the
  stale-frame off ends for intervals in which the power acted (164 ms p99 at 30 frames/s: 6
  frames of error moves, the bound over the limit, power zero 90 % of the fired time); an off
  not reported here (the watchdog's, the guard's) only makes the measure longer. Then
  ``m = ceil(h / period)`` frames;
* measures how far the error moves in that time: each cycle, the move, the distance between
  this estimate of the error vector and the one ``m`` frames before; the ``confidence``
  quantile of the moves (the last ``window`` cycles) is the uncertainty. It holds the tracking
  noise twice over and the error's own motion over the horizon (a servo lagging a fast
  breath, a forecast that misses), so it grows with what the loop does, not with a configured
  guess. (Two alternatives were measured in ``bench/duty_model.py`` and give less duty for no
  less error: extrapolating the error along its measured rate, since the rate of a noisy
  estimate is noisier than the error itself; and ``adaptive=True``, the last move plus the
  quantile of how much a move changes, which counts the noise twice more);
* adds ``model_margin_mm``, what no difference between frames can show (a bias common to
  every frame: the calibration chain, tracking a point beside the tissue), measured against
  the ground truth by ``bench/treatment.py``;
* and gives the plan's level while ``error + uncertainty + margin`` is within
  ``full_fraction`` of the limit, linearly down to zero at the limit, zero beyond, and zero
  while it cannot tell: fewer than ``min_samples`` measurements or measurements over less than
  ``min_span_s`` since the loop (re)started (a breath), fewer than ``2 m + 1``
  consecutive estimates since a gap (a loss, a re-acquisition), or no estimate. The error is the largest of
  the combined estimate's and each plane's own view: planes that disagree count against power.

Pure: the cycle passes its times in (CLOCK_MONOTONIC seconds).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from niuts_daemon.stages import TargetEstimate


def _check_level(planned_level: float) -> None:
    if (
        isinstance(planned_level, bool)
        or not isinstance(planned_level, (int, float))
        or not math.isfinite(planned_level)
        or not 0.0 <= planned_level <= 1.0
    ):
        raise ValueError(f"planned level {planned_level!r} is outside the calibrated range [0, 1]")


def ramp(planned_level: float, bound_mm: float | None, limit_mm: float, full_fraction: float = 0.5) -> float:
    """The paper's solution 2-1 on a bound of the error: the plan's level up to ``full_fraction``
    of the limit, linearly to zero at the limit, zero beyond or when the bound is unknown. A
    planned level outside [0, 1], NaN or inf is rejected (ValueError), never clamped."""
    _check_level(planned_level)
    if bound_mm is None or not math.isfinite(bound_mm) or bound_mm >= limit_mm:
        return 0.0
    full = full_fraction * limit_mm
    if bound_mm <= full:
        return float(planned_level)
    return float(planned_level * (limit_mm - bound_mm) / (limit_mm - full))


@dataclass
class PredictedErrorLaw:
    """The predicted-error power law's state: the recent error estimates, the distances they
    moved over the horizon, the frames' ages and the write-to-write intervals (see the module
    docstring)."""

    limit_mm: float
    frame_period_s: float
    confidence: float = 0.9
    model_margin_mm: float = 0.5
    full_fraction: float = 0.5
    window: int = 600
    min_samples: int = 30
    #: the moves must span this long (s) since the loop (re)started: a breath, so that their
    #: quantile has seen the breath's fast phase and not only the rest it restarted in
    min_span_s: float = 0.0
    adaptive: bool = False  # True: the recent move plus how much the move changes (tried: less duty, see above)
    _history: collections.deque = field(init=False)  # (t_cap, error vector) since the last gap
    _moves: collections.deque = field(init=False)
    _move_t: collections.deque = field(init=False)  # each move's capture time
    _ages: collections.deque = field(init=False)
    _intervals: collections.deque = field(init=False)
    _last_write: float | None = field(default=None, init=False)
    _moves_until: float | None = field(default=None, init=False)  # capture time of the last move kept
    _moves_span_s: float = field(default=0.0, init=False)  # time the moves watched: consecutive frames only
    _fresh: int = field(default=0, init=False)  # moves since the last restart
    #: after a restart that kept the moves measured before a fault, this many of the restarted
    #: loop's own are needed too (all ``min_samples`` after one that kept none)
    min_fresh: int = 10
    _in_force: bool = field(default=False, init=False)  # the last write is still what the output holds

    def __post_init__(self) -> None:
        if not (math.isfinite(self.limit_mm) and self.limit_mm > 0):
            raise ValueError(f"bad limit {self.limit_mm!r} mm")
        if not 0.5 <= self.confidence < 1.0:
            raise ValueError(f"confidence {self.confidence!r} is outside [0.5, 1)")
        if not (math.isfinite(self.min_span_s) and self.min_span_s >= 0):
            raise ValueError(f"bad span {self.min_span_s!r} s")
        if not 0.0 <= self.model_margin_mm < self.limit_mm:
            raise ValueError(f"model margin {self.model_margin_mm!r} mm leaves nothing of the {self.limit_mm} mm limit")
        self._history = collections.deque(maxlen=64)
        self._moves = collections.deque(maxlen=self.window)
        self._move_t = collections.deque(maxlen=self.window)
        self._ages = collections.deque(maxlen=self.window)
        self._intervals = collections.deque(maxlen=self.window)

    @property
    def screen_limit_mm(self) -> float:
        """A plane's own view of the error at or past this gives zero power under this law
        (the bound is at least that view plus the model margin): the early screen's limit."""
        return self.limit_mm - self.model_margin_mm

    def horizon_s(self) -> float:
        """From a frame's capture to the end of the interval its power acts in (the median
        age at the write plus the p99 write-to-write interval, at least one period)."""
        age = float(np.median(self._ages)) if self._ages else self.frame_period_s
        if len(self._intervals) < 10:
            interval = 2.0 * self.frame_period_s
        else:
            interval = max(self.frame_period_s, float(np.percentile(self._intervals, 99)))
        return age + interval

    def frames_back(self) -> int:
        """The horizon in frames (at least one)."""
        return max(1, math.ceil(self.horizon_s() / self.frame_period_s - 1e-9))

    def observe(self, t_cap: float, error_mm: np.ndarray | None) -> None:
        """This cycle's estimate of the error vector at its frame's capture time (None: no
        estimate, a gap). Scores how far the error moved over the horizon."""
        if error_mm is None or not np.all(np.isfinite(error_mm)):
            self._history.clear()
            return
        h = self._history
        if h and not (h[-1][0] < t_cap <= h[-1][0] + 3.0 * self.frame_period_s):
            h.clear()  # a gap: what came before says nothing about the step across it
        e = np.asarray(error_mm, dtype=float)
        h.append((t_cap, e))
        m = self.frames_back()
        if len(h) > m:
            move = float(np.linalg.norm(e - h[-1 - m][1]))
            if not self.adaptive:
                self._add_move(t_cap, move)
            elif len(h) > 2 * m:  # how far this move is from the one before it (the persistence forecast's miss)
                self._add_move(t_cap, abs(move - float(np.linalg.norm(h[-1 - m][1] - h[-1 - 2 * m][1]))))

    def _add_move(self, t_cap: float, move: float) -> None:
        self._moves.append(move)
        self._move_t.append(t_cap)
        self._fresh += 1
        last = self._moves_until
        if last is not None and last < t_cap <= last + 3.0 * self.frame_period_s:
            self._moves_span_s += t_cap - last  # a loss between two moves is time nobody watched: not counted
        self._moves_until = t_cap

    def ended(self, t: float) -> None:
        """The output was turned off at t, ahead of the next write (the cycle's trip line): the
        last write was in force until then."""
        if self._in_force and self._last_write is not None and t >= self._last_write:
            self._intervals.append(max(t - self._last_write, 0.0))
            self._in_force = False

    def restart(self, keep_before: float | None = None) -> None:
        """The loop restarts (a fault acknowledged, following started): forget the error's
        history, and the moves that measured another loop (axes stopped by a drive fault while
        the target breathed on: moves of many millimetres that held the quantile up, and power
        off, for the whole window after the treatment went on; bench/treatment.py at 30
        frames/s). ``keep_before``: the moves captured before it measured this loop and are
        kept (a fault acknowledged: the loop as it ran up to the fault); None: none are (the
        loop starts following). No power again until ``min_samples`` moves are measured over
        at least ``min_span_s`` (a breath: a loop restarted in the breath's rest would
        otherwise be judged on the rest's small moves alone), ``min_fresh`` of them (all
        ``min_samples`` when none were kept) since this restart. The timing (the frames' ages,
        the write intervals) is the machine's and is kept."""
        self._history.clear()
        if keep_before is None:
            self._moves.clear()
            self._move_t.clear()
        else:
            while self._move_t and self._move_t[-1] >= keep_before:
                self._move_t.pop()
                self._moves.pop()
        span, last = 0.0, None  # the time the kept moves watched
        for t in self._move_t:
            if last is not None and last < t <= last + 3.0 * self.frame_period_s:
                span += t - last
            last = t
        self._moves_span_s, self._moves_until = span, last
        self._fresh = 0

    def wrote(self, t: float, t_cap: float | None = None) -> None:
        """The cycle wrote the power output at t (for the frame captured at ``t_cap``): the
        write-to-write interval and the frame's age at the write are measured."""
        if self._in_force and self._last_write is not None and t > self._last_write:
            self._intervals.append(t - self._last_write)
        self._last_write, self._in_force = t, True
        if t_cap is not None and t >= t_cap:
            self._ages.append(t - t_cap)

    def uncertainty_mm(self) -> float | None:
        """How far the error may move over the horizon, with the required confidence; None
        until there are ``min_samples`` measurements over ``min_span_s``. Adaptive: the last move over the horizon
        plus the ``confidence`` quantile of how much a move differs from the one before it (a
        breath's rest needs little margin, its fast phase much). Otherwise the quantile of all
        moves."""
        if len(self._moves) < self.min_samples or self._fresh < min(self.min_fresh, self.min_samples):
            return None
        if self._moves_span_s < self.min_span_s:
            return None
        q = float(np.quantile(self._moves, self.confidence))
        if not self.adaptive:
            return q
        h, m = self._history, self.frames_back()
        if len(h) <= m:
            return None
        return q + float(np.linalg.norm(h[-1][1] - h[-1 - m][1]))

    def bound_mm(self, est: TargetEstimate) -> float | None:
        """The error the power written now may meet while it acts, with the required
        confidence (mm); None when it cannot be told."""
        worst = est.worst_error_mm
        u = self.uncertainty_mm()
        if worst is None or u is None or len(self._history) <= (2 if self.adaptive else 1) * self.frames_back():
            return None
        return worst + u + self.model_margin_mm

    def level(self, planned_level: float, est: TargetEstimate) -> float:
        """The level asked of safety for this cycle (see :func:`ramp`)."""
        _check_level(planned_level)
        return ramp(planned_level, self.bound_mm(est), self.limit_mm, self.full_fraction)


class TargetMotion:
    """How fast the aimed point moves in the base frame, measured from the trusted estimates
    alone (model-free: no breathing pattern, no forecast): the straight-line velocity between
    the newest estimate and the oldest one within ``span_s``, once ``min_samples`` estimates
    are in it (two frame intervals or more, so one frame's tracking noise is not taken for
    motion). A gap (an untrusted cycle) starts it afresh: a velocity across a loss or a
    re-acquisition is no measurement."""

    def __init__(self, span_s: float, min_samples: int = 3, min_spacing_s: float = 0.0):
        self.span_s, self.min_samples, self.min_spacing_s = span_s, max(2, min_samples), min_spacing_s
        # a loaded machine's cycle that takes every other frame: up to twice the span, so that
        # min_samples estimates are still found (no velocity would be no power, at rest too)
        self.max_span_s = 2.0 * span_s
        self._hist: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=32)

    def add(self, t: float, target_mm: np.ndarray | None) -> None:
        """A cycle's estimate (its frames' capture time); None (untrusted) breaks the history."""
        if target_mm is None:
            self._hist.clear()
            return
        if self._hist and t <= self._hist[-1][0]:
            return
        self._hist.append((t, np.asarray(target_mm, dtype=float).copy()))
        while self._hist and t - self._hist[0][0] > self.max_span_s:
            self._hist.popleft()

    def velocity(self) -> np.ndarray | None:
        """mm/s, or None while fewer than ``min_samples`` estimates are in the span (or, when
        frames were skipped, in twice the span)."""
        t1, p1 = self._hist[-1] if self._hist else (0.0, None)
        within = [h for h in self._hist if t1 - h[0] <= self.span_s]
        if len(within) < self.min_samples:
            within = list(self._hist)
        if p1 is None or len(within) < self.min_samples:
            return None
        t0, p0 = within[0]
        # frames of a source come a frame period apart: estimates captured closer than
        # ``min_spacing_s`` (half a period: nothing a real source delivers, but back-to-back test
        # frames) are not taken for a speed of their sub-pixel differences
        return (p1 - p0) / max(t1 - t0, (len(within) - 1) * self.min_spacing_s)


def focus_path_mm(
    ts: np.ndarray, focus_now_mm: np.ndarray, t_write: float, setpoint_mm: np.ndarray, reach_s: float
) -> np.ndarray:
    """Where the focus is at the times ``ts`` (N,) after a write at ``t_write``: from where the
    drives report it now, linearly to this cycle's setpoint over ``reach_s`` (a CiA 402 drive
    in cyclic synchronous position interpolates to its setpoint over the period after the
    SYNC), then held there (no further write: the frames stopped). Returns (N, 3) mm."""
    a = np.clip((np.asarray(ts, dtype=float) - t_write) / max(reach_s, 1e-9), 0.0, 1.0)[:, None]
    f0 = np.asarray(focus_now_mm, dtype=float)
    return f0 + a * (np.asarray(setpoint_mm, dtype=float) - f0)


def acting_error_mm(target_path_mm: np.ndarray, focus_path: np.ndarray) -> float:
    """The error over the interval the power written now acts in, from what the cycle knows
    rather than from the frame alone: the largest distance between the target's path over the
    interval (the aimed point at the frame's capture carried along the breathing forecast, or
    along its measured velocity) and the focus's (:func:`focus_path_mm`), sampled at the same
    times (both (N, 3) mm).

    The frame's own error describes the moment of capture, a latency (40-70 ms at 30 frames/s)
    before the power acts. A servo that overshoots and turns back while the tissue moves on (a
    treatment run at 30 frames/s measured it: an estimate of 0.32 mm and 0.64 mm while the
    focus was truly 0.85-1.58 mm off, the power on), or one that lags a target accelerating out
    of the breath's pause (the end-to-end test's untuned patient, 20 mm breathing: the frame's
    error within the law's zero while the focus was truly 1.5-1.7 mm off), is seen here, in the
    setpoint against the forecast."""
    d = np.asarray(target_path_mm, dtype=float) - np.asarray(focus_path, dtype=float)
    return float(np.max(np.linalg.norm(d, axis=-1)))


__all__ = ["PredictedErrorLaw", "TargetMotion", "acting_error_mm", "focus_path_mm", "ramp"]
