"""The joints' ranges and speeds, in model order: what every kinematic model checks against."""

from __future__ import annotations

import math

import numpy as np

from niuts_daemon.config import RobotConfig
from niuts_daemon.errors import Unreachable


class JointLimits:
    """Range and speed of every joint, in model order."""

    def __init__(self, robot: RobotConfig):
        self.names = tuple(j.name for j in robot.joints)
        self.lo = np.array([j.min for j in robot.joints], dtype=float)
        self.hi = np.array([j.max for j in robot.joints], dtype=float)
        self.vmax = np.array([j.max_speed for j in robot.joints], dtype=float)

    def check(self, q: np.ndarray) -> None:
        """Raise Unreachable when any joint value is non-finite or outside its range."""
        q = np.asarray(q, dtype=float)
        if q.shape != self.lo.shape:
            raise Unreachable(f"expected {len(self.lo)} joint values, got {q.shape}")
        for name, v, lo, hi in zip(self.names, q, self.lo, self.hi, strict=True):
            if not math.isfinite(v):
                raise Unreachable(f"joint {name} would be {v!r}")
            if not lo <= v <= hi:
                raise Unreachable(f"joint {name} = {v:.3f} outside its range [{lo:g}, {hi:g}]")
