"""Respiratory motion of the target: a Lujan-type cos^2n model with cycle-to-cycle variation.

Lujan et al. (1999) model organ position as ``z(t) = z0 - b cos^2n(pi t / tau - phi)``: a long
rest at end-exhale and a shorter excursion to end-inhale. We use the same shape per breath,
``s(phase) = sin^2n(pi * phase)`` (0 at end-exhale, 1 at end-inhale; phase 0 is end-exhale),
with each breath drawing its own period and amplitude so that the motion is
quasi-periodic like a real patient's, and continuous with a continuous velocity at every
breath boundary (s and ds/dphase are both 0 there). A slow baseline drift (``drift_mm`` along a
random direction, period ``drift_period_s``) is added.
Pure and deterministic for a given seed: the ground truth of the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BreathingParams:
    """Parameters of the motion model (lengths mm, times s)."""

    pp_mm: tuple[float, float, float]
    period_s: float
    shape_n: int
    jitter: float
    drift_mm: float = 1.0
    drift_period_s: float = 120.0
    seed: int = 1


class Breathing:
    """Target displacement ``d(t)`` in the base frame, mm; ``d(0) = 0``.

    Breaths are generated lazily and kept, so ``displacement(t)`` may be queried at any
    t >= 0 in any order and always gives the same answer.
    """

    def __init__(self, p: BreathingParams):
        self.p = p
        self._rng = np.random.default_rng(p.seed)
        self._starts = [0.0]
        self._periods: list[float] = []
        self._amps: list[float] = []
        drift_dir = self._rng.normal(size=3)
        self._drift_dir = drift_dir / np.linalg.norm(drift_dir)

    def _extend(self, t: float) -> None:
        while self._starts[-1] <= t:
            j = self.p.jitter
            period = self.p.period_s * float(np.clip(1 + j * self._rng.normal(), 0.6, 1.4))
            amp = float(np.clip(1 + j * self._rng.normal(), 0.5, 1.5))
            self._periods.append(period)
            self._amps.append(amp)
            self._starts.append(self._starts[-1] + period)

    def breath_at(self, t: float) -> tuple[int, float]:
        """(index of the breath, phase in [0, 1)) at time t."""
        self._extend(t)
        # breaths are few (one per few seconds): a bisection is plenty
        lo, hi = 0, len(self._periods) - 1
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if self._starts[mid] <= t:
                lo = mid
            else:
                hi = mid - 1
        return lo, (t - self._starts[lo]) / self._periods[lo]

    def shape(self, phase: float) -> float:
        """s(phase) = sin^2n(pi phase): Lujan's cos^2n shifted so a breath starts at end-exhale."""
        return math.sin(math.pi * phase) ** (2 * self.p.shape_n)

    def displacement(self, t: float) -> np.ndarray:
        """Displacement of the target from its start position at time t (s), mm."""
        if t < 0:
            t = 0.0
        k, phase = self.breath_at(t)
        s = self.shape(phase) * self._amps[k]
        drift = self._drift_dir * self.p.drift_mm * math.sin(2 * math.pi * t / self.p.drift_period_s)
        return np.asarray(self.p.pp_mm, dtype=float) * s + drift
