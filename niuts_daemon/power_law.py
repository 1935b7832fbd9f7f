"""The power law on the predicted error: HIFU power decided on where the error will be while
the power acts, with the estimate's own uncertainty measured as it runs.

The margin law (:func:`niuts_daemon.stages.power_request`) judges the error measured in the
frame, takes the worst of the last cycles and subtracts a fixed margin. But the power written
now acts from the write until the next write, while the frame was captured a latency ago: the
error that matters is the error over that interval. This law (``target.power_law =
"predicted"``):

* predicts the error vector e (target minus focus, base frame) across the interval the power
  will act in, from its capture time: ``e + r h`` at the interval's start (``h0``, the frame's
  age at the write) and end (``h1 = h0 +`` the write-to-write interval, its p99 over the
  recent cycles, at least one frame period), r the error's own rate (smoothed differences);
  the norm is convex along that line, so the larger end is the worst over the interval;
* measures how wrong that prediction is: each cycle, the previous cycle's prediction for this
  frame's capture time against this frame's estimate; the ``confidence`` quantile of those
  residuals (the last ``window`` cycles), scaled up by the horizon (``h1`` over the frame
  interval), is the uncertainty;
* adds ``model_margin_mm``, what no residual can show (a bias common to every frame: the
  calibration chain, tracking a point beside the tissue), measured against the ground truth by
  ``bench/treatment.py``;
* and gives the plan's level while that bound is within ``full_fraction`` of the limit,
  linearly down to zero at the limit, zero beyond, and zero while it cannot tell: fewer than
  ``min_samples`` residuals, fewer than 3 consecutive estimates since a gap (a loss, a
  re-acquisition), or no estimate. Each plane's own view of the error counts too (grown by the
  rate's norm over the horizon): planes that disagree count against power.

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
    """The predicted-error power law's state: the error's rate, the residuals of its own
    predictions, and the write-to-write intervals (see the module docstring)."""

    limit_mm: float
    frame_period_s: float
    confidence: float = 0.99
    model_margin_mm: float = 0.25
    full_fraction: float = 0.5
    window: int = 600
    min_samples: int = 30
    rate_smoothing: float = 0.5
    _last: tuple[float, np.ndarray] | None = field(default=None, init=False)
    _rate: np.ndarray | None = field(default=None, init=False)
    _run: int = field(default=0, init=False)  # consecutive estimates since the last gap
    _residuals: collections.deque = field(init=False)
    _dts: collections.deque = field(init=False)
    _intervals: collections.deque = field(init=False)
    _last_write: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.limit_mm) and self.limit_mm > 0):
            raise ValueError(f"bad limit {self.limit_mm!r} mm")
        if not 0.5 <= self.confidence < 1.0:
            raise ValueError(f"confidence {self.confidence!r} is outside [0.5, 1)")
        if not 0.0 <= self.model_margin_mm < self.limit_mm:
            raise ValueError(f"model margin {self.model_margin_mm!r} mm leaves nothing of the {self.limit_mm} mm limit")
        self._residuals = collections.deque(maxlen=self.window)
        self._dts = collections.deque(maxlen=self.window)
        self._intervals = collections.deque(maxlen=self.window)

    @property
    def screen_limit_mm(self) -> float:
        """A plane's own view of the error at or past this gives zero power under this law
        (the bound is at least that view plus the model margin): the early screen's limit."""
        return self.limit_mm - self.model_margin_mm

    def observe(self, t_cap: float, error_mm: np.ndarray | None) -> None:
        """This cycle's estimate of the error vector at its frame's capture time (None: no
        estimate). Scores the previous prediction, then updates the rate."""
        if error_mm is None or not np.all(np.isfinite(error_mm)):
            self._last, self._rate, self._run = None, None, 0
            return
        e = np.asarray(error_mm, dtype=float)
        last = self._last
        if last is not None and t_cap > last[0] and t_cap - last[0] <= 3.0 * self.frame_period_s:
            dt = t_cap - last[0]
            if self._rate is not None:
                self._residuals.append(float(np.linalg.norm(e - (last[1] + self._rate * dt))))
                self._dts.append(dt)
            raw = (e - last[1]) / dt
            s = self.rate_smoothing
            self._rate = raw if self._rate is None else (1 - s) * self._rate + s * raw
            self._run += 1
        else:  # a gap: the rate across it means nothing
            self._rate, self._run = None, 1
        self._last = (t_cap, e)

    def wrote(self, t: float) -> None:
        """The cycle wrote the power output at t: the write-to-write interval is measured."""
        if self._last_write is not None and t > self._last_write:
            self._intervals.append(t - self._last_write)
        self._last_write = t

    def act_interval_s(self) -> float:
        """How long a write acts: the p99 write-to-write interval, at least one frame period."""
        if len(self._intervals) < 10:
            return 2.0 * self.frame_period_s
        return max(self.frame_period_s, float(np.percentile(self._intervals, 99)))

    def uncertainty_mm(self, horizon_s: float) -> float | None:
        """The ``confidence`` quantile of the prediction residuals, scaled to the horizon; None
        until there are ``min_samples`` of them."""
        if len(self._residuals) < self.min_samples:
            return None
        q = float(np.quantile(self._residuals, self.confidence))
        return q * max(1.0, horizon_s / float(np.median(self._dts)))

    def bound_mm(self, est: TargetEstimate, t_cap: float, t_write: float) -> float | None:
        """The error the power written at ``t_write`` may meet while it acts, with the required
        confidence (mm); None when it cannot be told."""
        e = est.error_mm
        worst = est.worst_error_mm
        if e is None or worst is None or self._rate is None or self._run < 3:
            return None
        h0 = max(0.0, t_write - t_cap)
        h1 = h0 + self.act_interval_s()
        u = self.uncertainty_mm(h1)
        if u is None:
            return None
        e = np.asarray(e, dtype=float)
        pred = max(float(np.linalg.norm(e + self._rate * h0)), float(np.linalg.norm(e + self._rate * h1)))
        planes = max((p for p in est.plane_errors_mm if p is not None), default=0.0)
        pred = max(pred, planes + float(np.linalg.norm(self._rate)) * h1)
        return pred + u + self.model_margin_mm

    def level(self, planned_level: float, est: TargetEstimate, t_cap: float, t_write: float) -> float:
        """The level asked of safety for this cycle (see :func:`ramp`)."""
        _check_level(planned_level)
        return ramp(planned_level, self.bound_mm(est, t_cap, t_write), self.limit_mm, self.full_fraction)


__all__ = ["PredictedErrorLaw", "ramp"]
