"""The robot's joints as its drives report them: read once per cycle, kept for a short while.

The probes ride on the robot, so an image must be placed with the pose the robot had when
the image was captured, not the one it has when the cycle runs (at 45 mm/s, 30 ms is
1.4 mm): :meth:`JointReports.at` interpolates each joint between its recent reports.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.base import MotorAxis
from niuts_daemon.errors import DeviceError


@dataclass(frozen=True, slots=True)
class JointReading:
    """One cycle's reading of every joint: positions, and whether every drive is fit to follow."""

    q: np.ndarray
    ok: bool
    why: str  # the last drive problem found ("" when ok)


class JointReports:
    """Reads the axes' own reports and keeps the last 16 (time, position) of each joint."""

    def __init__(self, axes: Sequence[MotorAxis], max_age_s: Sequence[float], home: Sequence[float]):
        self.axes = list(axes)
        self.max_age_s = list(max_age_s)
        self.home = np.asarray(home, dtype=float)
        self._hist: list[collections.deque[tuple[float, float]]] = [collections.deque(maxlen=16) for _ in self.axes]

    def read(self, now: float) -> JointReading:
        """Every joint's latest report; a drive that fails, reports a fault or whose report is
        older than its ``max_age_s`` makes the reading not ok (a missing position reads as home)."""
        q = np.empty(len(self.axes))
        ok, why = True, ""
        for i, (axis, max_age) in enumerate(zip(self.axes, self.max_age_s, strict=True)):
            try:
                q[i], t = axis.actual()
            except DeviceError as exc:
                q[i], ok, why = math.nan, False, str(exc)
                continue
            h = self._hist[i]
            if math.isfinite(q[i]) and (not h or t > h[-1][0]):
                h.append((t, float(q[i])))
            healthy, reason = axis.healthy
            if not healthy:
                ok, why = False, f"{axis.name}: {reason}"
            elif now - t > max_age:
                ok, why = False, f"{axis.name}: position report {(now - t) * 1e3:.0f} ms old"
        if not np.all(np.isfinite(q)):
            q = np.where(np.isfinite(q), q, self.home)
        return JointReading(q, ok, why)

    def at(self, t: float, q_now: np.ndarray) -> np.ndarray:
        """The joints at time ``t`` (a frame's capture), interpolated between their reports
        (``q_now`` for a joint with fewer than two)."""
        q = q_now.copy()
        for i, h in enumerate(self._hist):
            if len(h) >= 2:
                ts = np.fromiter((s[0] for s in h), float, len(h))
                vs = np.fromiter((s[1] for s in h), float, len(h))
                q[i] = float(np.interp(t, ts, vs))
        return q
