"""Point-to-point trajectories for the robot outside tracking (home, jog, move, rotate, scan). Pure.

A motion is a geometric path ``q(s)``, s from 0 to 1 (a straight line in joint space, or in the
task space through the inverse kinematics, so that the focus goes straight or stays put), and
a trapezoidal time scaling ``s(t)``: constant acceleration, a cruise, constant deceleration.
The scaling is chosen so that every joint stays within its ``max_speed`` and ``max_accel``
along the whole path::

    q' = dq/ds s'                    |q'_j|  <= D1_j v            <= vmax_j
    q'' = dq/ds s'' + d2q/ds2 s'^2   |q''_j| <= D1_j a + D2_j v^2  <= amax_j

with D1 and D2 the largest first and second derivatives of the path, measured on its samples
(and inflated by :data:`MARGIN`, for what lies between them). The path is evaluated exactly
(its own function) at every cycle, not interpolated between samples: the samples serve the
bounds and the reachability check, which every one of them must pass before anything moves.

A joint without ``max_accel`` is given :data:`DEFAULT_RAMP_S`: it may reach its full speed in
that time (a trapezoid needs a finite acceleration; the servo, without one, has a speed limit only).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: the inflation of the sampled path derivatives: what the path may do between two samples
MARGIN = 1.1
#: a joint without max_accel reaches its max_speed in this time, s
DEFAULT_RAMP_S = 0.25
#: a path derivative below this (mm or deg per unit of s) is no motion of the joint
STILL = 1e-9


@dataclass(frozen=True)
class Trajectory:
    """The joints along ``path`` (s in [0, 1] -> joint values) on a trapezoidal profile in s:
    acceleration ``a`` (1/s^2) up to the path speed ``v`` (1/s), a cruise, the same deceleration."""

    path: Callable[[float], np.ndarray]
    v: float
    a: float
    start: np.ndarray
    goal: np.ndarray

    @property
    def t_acc(self) -> float:
        """Time of the acceleration (and of the deceleration) phase, s."""
        return min(self.v / self.a, math.sqrt(1.0 / self.a))

    @property
    def v_peak(self) -> float:
        """The highest path speed reached (v, or less on a path too short to reach it), 1/s."""
        return self.a * self.t_acc

    @property
    def duration(self) -> float:
        """Total time from rest to rest, s."""
        ta = self.t_acc
        cruise = (1.0 - self.a * ta * ta) / self.v_peak if self.v_peak > 0 else 0.0
        return 2.0 * ta + max(cruise, 0.0)

    def s_at(self, t: float) -> float:
        """The path parameter at time t (0 before the start, 1 from the end on)."""
        ta, vp, a, T = self.t_acc, self.v_peak, self.a, self.duration
        if t <= 0.0:
            return 0.0
        if t >= T:
            return 1.0
        if t < ta:
            return 0.5 * a * t * t
        if t <= T - ta:
            return 0.5 * a * ta * ta + vp * (t - ta)
        r = T - t
        return 1.0 - 0.5 * a * r * r

    def at(self, t: float) -> np.ndarray:
        """The joint values at time t from the start (the goal's exactly from the end on)."""
        s = self.s_at(t)
        if s >= 1.0:
            return self.goal.copy()
        if s <= 0.0:
            return self.start.copy()
        return np.asarray(self.path(s), dtype=float)


def accelerations(max_speed: np.ndarray, max_accel: list[float | None] | np.ndarray) -> np.ndarray:
    """Each joint's acceleration limit: its ``max_accel``, or max_speed / DEFAULT_RAMP_S without one."""
    v = np.asarray(max_speed, dtype=float)
    return np.array(
        [float(a) if a is not None else vi / DEFAULT_RAMP_S for vi, a in zip(v, max_accel, strict=True)], dtype=float
    )


def sample_path(path: Callable[[float], np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n + 1`` samples of the path at evenly spaced s: (s, q). Whatever the path raises
    (Unreachable, naming the joint) propagates: a motion with a bad sample never starts."""
    s = np.linspace(0.0, 1.0, n + 1)
    return s, np.array([np.asarray(path(float(x)), dtype=float) for x in s])


def time_scale(
    path: Callable[[float], np.ndarray],
    qs: np.ndarray,
    vmax: np.ndarray,
    amax: np.ndarray,
    path_speed: float | None = None,
) -> Trajectory:
    """The fastest trapezoidal profile along ``path`` (its samples ``qs`` at evenly spaced s)
    that keeps every joint within ``vmax`` and ``amax``; ``path_speed`` (1/s) caps the path
    speed further (a lower speed asked with the command). A path that moves no joint takes no time."""
    qs = np.asarray(qs, dtype=float)
    vmax = np.asarray(vmax, dtype=float)
    amax = np.asarray(amax, dtype=float)
    if qs.ndim != 2 or len(qs) < 2 or qs.shape[1] != len(vmax) or len(amax) != len(vmax):
        raise ValueError(f"path samples of shape {qs.shape} for {len(vmax)} joints")
    if not (np.all(vmax > 0) and np.all(amax > 0)):
        raise ValueError(f"speed and acceleration limits must be positive: {vmax}, {amax}")
    if path_speed is not None and not (math.isfinite(path_speed) and path_speed > 0):
        raise ValueError(f"path speed {path_speed!r} must be positive")
    ds = 1.0 / (len(qs) - 1)
    slope = np.diff(qs, axis=0) / ds  # dq/ds per segment
    d1 = np.max(np.abs(slope), axis=0) * MARGIN
    d2 = np.max(np.abs(np.diff(slope, axis=0)), axis=0) / ds * MARGIN if len(slope) > 1 else np.zeros(len(vmax))
    start, goal = qs[0].copy(), qs[-1].copy()
    moving = d1 > STILL
    if not np.any(moving):  # nothing to move: done at once
        return Trajectory(path, 1e9, 1e9, start, goal)
    v = float(np.min(vmax[moving] / d1[moving]))
    curved = d2 > STILL
    if np.any(curved):  # leave half of each joint's acceleration for the path's curvature at full speed
        v = min(v, float(np.min(np.sqrt(0.5 * amax[curved] / d2[curved]))))
    if path_speed is not None:
        v = min(v, path_speed)
    a = float(np.min((amax[moving] - np.where(curved, d2, 0.0)[moving] * v * v) / d1[moving]))
    return Trajectory(path, v, a, start, goal)


def joint_speeds(traj: Trajectory, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The joints' velocities and accelerations by finite differences at time step ``dt``
    over the whole trajectory (what a drive commanded every ``dt`` would see): (v, a) arrays
    of shape (steps, joints). For checks and benchmarks."""
    t = np.arange(0.0, traj.duration + 2 * dt, dt)
    q = np.array([traj.at(float(x)) for x in t])
    v = np.diff(q, axis=0) / dt
    return v, np.diff(v, axis=0) / dt
