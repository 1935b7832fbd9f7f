"""Motion consistency for re-acquiring a lost target: what keeps a look-alike from being trusted.

A lost target is re-acquired by searching for it again, and the best match somewhere else in
the image can be an identical structure (the next wire dot of an N-wire phantom, another
vessel of the same calibre). Two pieces of evidence from the motion itself decide whether a
re-acquired match can be the target:

* :class:`Chain`: the lost target followed frame to frame from its last trusted position,
  each step within the motion model's jump of where the chain's own velocity puts it. The
  match need not be trusted (a rival peak, a ridge, bank entries that disagree) to carry the
  chain on: it only has to correlate and be where the motion allows. While the chain holds,
  re-acquisition searches around it, so a look-alike that never connects to the target's path
  is never a candidate. A chain with no match for ``misses`` frames in a row is broken.
* :func:`plausible`: the largest displacement from the last trusted position that the
  measured motion allows over the loss (the fastest speed measured while trusted, times a
  factor, times the loss's length, plus the jump allowed in one frame). A whole-frame match
  further away is not the target, however well it correlates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Chain:
    """A lost target followed frame to frame (untrusted) from its last trusted position."""

    pos: np.ndarray | None = None
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    t: float = 0.0
    misses: int = 0
    seen: tuple[np.ndarray, float] | None = None  # the last match that carried the chain, kept after it breaks

    @property
    def alive(self) -> bool:
        """The chain still connects to the last trusted position."""
        return self.pos is not None

    def start(self, xy: tuple[float, float], vel: np.ndarray, t: float) -> None:
        """Begin at the last trusted position ``xy`` (px) with the measured velocity (px/s)."""
        self.pos = np.asarray(xy, dtype=float)
        self.vel = np.asarray(vel, dtype=float)
        self.t = t
        self.misses = 0
        self.seen = (self.pos.copy(), t)

    def stop(self) -> None:
        """Break the chain (the target is trusted again, or the chain lost it)."""
        self.pos = None
        self.misses = 0

    def predict(self, t: float) -> np.ndarray | None:
        """Where the chain's velocity puts the target at t; None when the chain is broken."""
        if self.pos is None:
            return None
        return self.pos + self.vel * (t - self.t)

    def follow(self, xy: tuple[float, float], t: float, matched: bool, max_misses: int) -> bool:
        """Carry the chain to ``xy`` at t when ``matched`` (the match correlates and lies within
        the jump allowed of :meth:`predict`); count a miss otherwise. Returns ``matched``."""
        if self.pos is None:
            return False
        if not matched:
            self.misses += 1
            # a chain with no match must not run away on its last velocity: it slows down, and
            # the search around it stays where the target was last seen
            self.vel = 0.5 * self.vel
            if self.misses > max_misses:
                self.stop()
            return False
        new = np.asarray(xy, dtype=float)
        dt = t - self.t
        if dt > 0:
            # smoothed: one frame's jitter (a wobbling echo) must not become the chain's velocity
            self.vel = 0.7 * self.vel + 0.3 * (new - self.pos) / dt
        self.pos, self.t, self.misses = new, t, 0
        self.seen = (new.copy(), t)
        return True


def measured_speed(
    hist_t: list[float], hist_xy: list[tuple[float, float]], window_s: float = 2.0, span_s: float = 0.4
) -> float:
    """The fastest speed (px/s) of the trusted history's last ``window_s``, each measured over
    at least ``span_s``: frame to frame, a match's sub-pixel jitter would read as speed."""
    if len(hist_t) < 2:
        return 0.0
    t = np.asarray(hist_t)
    xy = np.asarray(hist_xy, dtype=float)
    keep = t >= t[-1] - window_s
    t, xy = t[keep], xy[keep]
    best = 0.0
    for i in range(len(t)):
        j = int(np.searchsorted(t, t[i] + span_s))
        if j >= len(t):
            break
        best = max(best, float(np.hypot(*(xy[j] - xy[i]))) / (t[j] - t[i]))
    if best == 0.0 and len(t) >= 2 and t[-1] > t[0]:  # a history shorter than span_s
        best = float(np.hypot(*(xy[-1] - xy[0]))) / (t[-1] - t[0])
    return best


def velocity(hist_t: list[float], hist_xy: list[tuple[float, float]], span: int = 3) -> np.ndarray:
    """The trusted history's velocity (px/s) over its last ``span`` samples (zero without two)."""
    if len(hist_t) < 2:
        return np.zeros(2)
    k = min(span, len(hist_t) - 1)
    dt = hist_t[-1] - hist_t[-1 - k]
    if dt <= 1e-6:
        return np.zeros(2)
    return (np.asarray(hist_xy[-1], dtype=float) - np.asarray(hist_xy[-1 - k], dtype=float)) / dt


def plausible(
    xy: tuple[float, float],
    last: tuple[float, float],
    loss_s: float,
    speed_px_s: float,
    max_jump_px: float,
    factor: float,
    min_speed_px_s: float,
) -> bool:
    """Can the target have moved from ``last`` to ``xy`` in ``loss_s`` at the measured speed?"""
    reach = max_jump_px + factor * max(speed_px_s, min_speed_px_s) * max(loss_s, 0.0)
    return bool(np.hypot(xy[0] - last[0], xy[1] - last[1]) <= reach)
