"""Robot motions outside tracking for the 5-DOF robot, as checked joint paths (pure; not wired).

The operator's commands the breast workflow needs (issue 16) reduce to joint paths that must be
reachable at every sample and within every joint's speed:

* :func:`move_to_pose`: one pose (theta, x, y, z, phi) -> joints, or the kinematics' reason;
* :func:`rotate_about_focus`: turn the beam about a fixed focus with J1 (phi), the mechanism's
  x and y following so that the focus stays where it is;
* :func:`linear_scan`: the focus along a base axis at a constant speed with the beam fixed, the
  scan of Tang et al. section 3.4, sampled at the frame period, so each frame's pose is known.

Every path comes back as times and joint values; a sample that cannot be reached, or a step
that would need a joint faster than its ``max_speed``, raises :class:`Unreachable` naming the
sample (time) and the joint. The cycle is to stream these setpoints with its usual speed and
acceleration limits; the daemon's operations would expose them as ``ctl`` commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from niuts_daemon.errors import Unreachable

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class JointPath:
    """Joint values (n, joints) at times t (n,), with the base-frame focus of each sample."""

    t: np.ndarray
    q: np.ndarray
    focus_mm: np.ndarray


def _mechanism_pose(focus_base, theta: float, phi: float) -> tuple[float, float, float, float, float]:
    p = math.radians(phi)
    x, y, z = (float(v) for v in focus_base)
    return theta, math.cos(p) * x + math.sin(p) * y, -math.sin(p) * x + math.cos(p) * y, z, phi


def move_to_pose(kin, pose) -> np.ndarray:
    """Joints for the pose (theta deg, x, y, z mm in the mechanism frame, phi deg); Unreachable with the reason."""
    return kin.inverse(pose)


def _check_speeds(kin, t: np.ndarray, q: np.ndarray) -> None:
    if len(t) < 2:
        return
    v = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
    over = v > kin.limits.vmax[None, :] * (1 + 1e-9)
    if over.any():
        i, j = np.argwhere(over)[0]
        raise Unreachable(
            f"at t = {t[i + 1]:.3f} s joint {kin.joint_names[j]} would move at {v[i, j]:.2f}/s, "
            f"over its max_speed {kin.limits.vmax[j]:g}/s"
        )


def _solve_all(kin, t: np.ndarray, poses: list) -> np.ndarray:
    q = []
    for ti, pose in zip(t, poses, strict=True):
        try:
            q.append(kin.inverse(pose))
        except Unreachable as exc:
            raise Unreachable(f"at t = {ti:.3f} s (pose {tuple(round(v, 3) for v in pose)}): {exc}") from None
    return np.array(q)


def rotate_about_focus(
    kin, focus_base, theta: float, phi_from: float, phi_to: float, speed_deg_s: float, dt: float
) -> JointPath:
    """J1 from phi_from to phi_to at speed_deg_s with the focus fixed in the base frame."""
    if speed_deg_s <= 0 or dt <= 0:
        raise ValueError(f"speed and dt must be positive, got {speed_deg_s}, {dt}")
    n = max(1, math.ceil(abs(phi_to - phi_from) / speed_deg_s / dt))
    phis = np.linspace(phi_from, phi_to, n + 1)
    t = np.arange(n + 1) * abs(phi_to - phi_from) / speed_deg_s / n if phi_to != phi_from else np.zeros(1)
    poses = [_mechanism_pose(focus_base, theta, float(ph)) for ph in phis[: len(t)]]
    q = _solve_all(kin, t, poses)
    _check_speeds(kin, t, q)
    return JointPath(t, q, np.tile(np.asarray(focus_base, dtype=float), (len(t), 1)))


def linear_scan(
    kin, start_focus_base, theta: float, phi: float, axis: str, length_mm: float, speed_mm_s: float, dt: float
) -> JointPath:
    """The focus from start along a base axis for length_mm at speed_mm_s (beam fixed), sampled every dt."""
    if axis not in AXES:
        raise ValueError(f"scan axis {axis!r}: expected one of x, y, z")
    if speed_mm_s <= 0 or dt <= 0 or length_mm == 0:
        raise ValueError(f"speed, dt must be positive and length non-zero, got {speed_mm_s}, {dt}, {length_mm}")
    duration = abs(length_mm) / speed_mm_s
    n = max(1, math.ceil(duration / dt))
    t = np.linspace(0.0, duration, n + 1)
    focus = np.tile(np.asarray(start_focus_base, dtype=float), (n + 1, 1))
    focus[:, AXES[axis]] += np.sign(length_mm) * speed_mm_s * t
    q = _solve_all(kin, t, [_mechanism_pose(f, theta, phi) for f in focus])
    _check_speeds(kin, t, q)
    return JointPath(t, q, focus)
