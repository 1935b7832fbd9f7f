"""Prediction of the target's 3-D motion in the base frame, for the visual servo.

The breathing repeats: the last ``pattern_s`` seconds of the target's own trusted trajectory
(base frame, mm) are its breathing pattern, resampled at a fixed rate, and the next position
``horizon`` seconds ahead is the analog forecast of :class:`niuts_daemon.tracking.robust.Predictor`
(the recent ``history_s`` matched against every window of the pattern, the pattern's own
displacement after the best match added to the newest position). This is the method the
tracker uses in the image, applied to the quantity the servo needs, so it predicts across the
whole capture-to-motion latency. Until the pattern holds ``min_pattern_s`` (about 1.5
breaths) it is constant-velocity; a gap in the trusted trajectory longer than ``max_gap_s``
starts the pattern again.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from niuts_daemon.tracking.robust import Predictor


class BreathingPredictor:
    """The target's breathing pattern in the base frame, and its analog forecast."""

    def __init__(
        self,
        fs: float,
        pattern_s: float = 20.0,
        history_s: float = 0.5,
        min_pattern_s: float = 6.0,
        max_gap_s: float = 1.0,
    ):
        self.fs = fs
        self.min_n = int(min_pattern_s * fs)
        self.max_gap_s = max_gap_s
        self.history_s = history_s
        self.t: deque[float] = deque(maxlen=int(pattern_s * fs) + 1)
        self.p: deque[np.ndarray] = deque(maxlen=int(pattern_s * fs) + 1)
        # the resampled pattern and the analogs' match costs, valid until the next sample: a
        # cycle forecasts several times from one state (the forecast check, the goal and its
        # velocity, the acting error's path), and the search was a quarter of its CPU
        self._cache: tuple | None = None

    def reset(self) -> None:
        """Forget the pattern (after a loss longer than ``max_gap_s``)."""
        self.t.clear()
        self.p.clear()
        self._cache = None

    def add(self, t: float, p: np.ndarray) -> None:
        """A trusted position p (mm) at time t (s); out-of-order samples are ignored."""
        if self.t and (t <= self.t[-1] or t - self.t[-1] > self.max_gap_s):
            if t <= self.t[-1]:
                return
            self.reset()
        self.t.append(float(t))
        self.p.append(np.asarray(p, dtype=float))
        self._cache = None

    @property
    def ready(self) -> bool:
        """The pattern is long enough for the analog forecast."""
        return len(self.t) >= self.min_n

    def predict(self, horizon_s: float) -> np.ndarray | None:
        """Where the target will be ``horizon_s`` after the newest sample; None without data."""
        path = self.predict_path(np.array([horizon_s], dtype=float))
        return None if path is None else path[0]

    def predict_path(self, horizons_s: np.ndarray) -> np.ndarray | None:
        """Where the target will be at each of ``horizons_s`` (N,) after the newest sample,
        (N, 3) mm, from one search for the analogs; None without data."""
        if len(self.t) < 2:
            return None
        hs = np.asarray(horizons_s, dtype=float)
        t = np.asarray(self.t)
        p = np.asarray(self.p)
        if not self.ready:
            v = (p[-1] - p[-2]) / max(t[-1] - t[-2], 1e-6)
            return p[-1][None, :] + hs[:, None] * v[None, :]
        if self._cache is None:
            grid = np.arange(t[0], t[-1] + 1e-9, 1.0 / self.fs)
            pattern = np.column_stack([np.interp(grid, t, p[:, j]) for j in range(p.shape[1])])
            k = max(3, int(round(self.history_s * self.fs)))
            recent_t = t[-4 * k :]
            self._cache = (Predictor(pattern, self.fs, self.history_s), recent_t, p[-len(recent_t) :], {})
        pred, recent_t, recent_p, costs = self._cache
        return pred.predict_path(recent_t, recent_p, hs, costs=costs)
