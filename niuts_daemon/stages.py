"""The pure stages of the per-frame cycle, over frozen dataclasses.

    frames --track--> PlaneTrack per plane --locate--> TargetEstimate
           --servo--> ServoState, MotionCommand --power--> requested level
           --safety.interlocks.evaluate--> Verdict --(the loop writes)--> devices

Nothing here does I/O or reads a clock; the loop passes time in.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from niuts_daemon.errors import Unreachable
from niuts_daemon.robot.kinematics import Kinematics
from niuts_daemon.tracking.plain import PlaneTrack, Template


@dataclass(frozen=True, slots=True)
class PlaneGeom:
    """What the locate stage needs of one plane: E_xi_I (image mm -> ee) and pixel size."""

    ee_from_image: np.ndarray
    spacing: tuple[float, float]


@dataclass(frozen=True, slots=True)
class TargetEstimate:
    """The target and the servo error in the base frame (mm).

    ``error_mm`` (target minus focus) is None unless every plane is trusted and the planes
    agree; ``disagreement_mm`` is how far the planes disagree on the shared axis (depth).
    """

    trusted: bool
    error_mm: np.ndarray | None
    target_mm: np.ndarray | None
    focus_mm: np.ndarray
    disagreement_mm: float
    min_score: float
    why: str = ""
    follow_mm: np.ndarray | None = None  # where to steer: the target, or what the trusted planes see
    plane_errors_mm: tuple[float | None, ...] = ()  # each plane's own view of the error (plane_error)

    @property
    def follow(self) -> np.ndarray | None:
        """The point the servo may follow: the full target when trusted; otherwise the planes
        still trusted give the target along what they observe (nothing along the rest), so the
        robot keeps the lost plane on the target and it can re-acquire. Never used for power."""
        return self.target_mm if self.trusted else self.follow_mm

    @property
    def error_norm(self) -> float | None:
        """The length of the servo error (mm); None when the error is unknown."""
        return None if self.error_mm is None else float(np.linalg.norm(self.error_mm))

    @property
    def worst_error_mm(self) -> float | None:
        """The error that power is judged by: the combined estimate's, or a plane's own view
        of it where that is larger (planes that disagree count against power, not for it).
        None when any is unknown."""
        e = self.error_norm
        planes = [p for p in self.plane_errors_mm if p is not None]
        if e is None or len(planes) != len(self.plane_errors_mm):
            return None
        return max((e, *planes))


def locate(
    tracks: tuple[PlaneTrack, ...],
    templates: tuple[Template, ...],
    geoms: tuple[PlaneGeom, ...],
    base_from_ee: np.ndarray,
    focus_in_ee: np.ndarray,
    max_disagreement_mm: float,
) -> TargetEstimate:
    """Combine the in-plane matches into one target position and the servo error.

    Each plane constrains the target to the line through its match along the plane's
    normal: ``P_i (t - p_i) = 0`` with ``P_i = I - n_i n_i^T``. The least-squares (minimum
    norm) solution for ``e = t - f`` is exact for two perpendicular planes (depth measured
    twice and averaged) and, for one plane, leaves the unobserved out-of-plane error at 0.
    """
    focus = (base_from_ee @ np.append(focus_in_ee, 1.0))[:3]
    scores = [t.score for t in tracks]
    min_score = float(min(scores)) if scores else float("nan")
    if not all(t.trusted for t in tracks):
        lost = [i for i, t in enumerate(tracks) if not t.trusted]
        kept = [i for i, t in enumerate(tracks) if t.trusted]
        follow = None
        if kept:
            e, _, _ = _solve(
                [tracks[i] for i in kept], [templates[i] for i in kept], [geoms[i] for i in kept], base_from_ee, focus
            )
            follow = focus + e if np.all(np.isfinite(e)) else None
        return TargetEstimate(False, None, None, focus, float("nan"), min_score, f"planes not trusted: {lost}", follow)
    e, projs, points = _solve(tracks, templates, geoms, base_from_ee, focus)
    disagreement = float(sum(np.linalg.norm(P @ (p - focus - e)) for P, p in zip(projs, points, strict=True)))
    if not np.all(np.isfinite(e)):
        return TargetEstimate(False, None, None, focus, disagreement, min_score, "non-finite estimate")
    if disagreement > max_disagreement_mm:
        return TargetEstimate(
            False, None, None, focus, disagreement, min_score, f"planes disagree by {disagreement:.2f} mm"
        )
    return TargetEstimate(True, e, focus + e, focus, disagreement, min_score)


def plane_error(
    track: PlaneTrack,
    template: Template,
    geom: PlaneGeom,
    focus_in_ee: np.ndarray,
    offset_in_ee: np.ndarray | None = None,
) -> float | None:
    """One plane's own view of the servo error, mm: the in-plane distance from the focus to
    its match (plus ``offset_in_ee``, the treatment spot's offset from the target, in the
    end-effector frame). For a true match it is the 3-D error projected onto the plane, so it
    never exceeds the true error: one plane alone can tell that the error is over the limit, before the other plane's
    frame is in (the cycle's early screen). Both points are on the probe, so the robot's pose
    does not enter. None when the plane has no match."""
    c = track.center(template)
    if c is None:
        return None
    m = geom.ee_from_image
    d = (m @ np.array([c[0] * geom.spacing[0], c[1] * geom.spacing[1], 0.0, 1.0]))[:3] - focus_in_ee
    if offset_in_ee is not None:
        d = d + offset_in_ee
    n = m[:3, 2]
    return float(np.linalg.norm(d - n * float(n @ d)))


def _solve(tracks, templates, geoms, base_from_ee, focus):
    """Least-squares (minimum-norm) e = target - focus from the planes' matches."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    projs, points = [], []
    for tr, tpl, g in zip(tracks, templates, geoms, strict=True):  # one of each per plane
        u, v = tr.center(tpl)
        m = base_from_ee @ g.ee_from_image
        p = (m @ np.array([u * g.spacing[0], v * g.spacing[1], 0.0, 1.0]))[:3]
        n = m[:3, 2]
        proj = np.eye(3) - np.outer(n, n)
        a += proj
        b += proj @ (p - focus)
        projs.append(proj)
        points.append(p)
    e, *_ = np.linalg.lstsq(a, b, rcond=None)
    return e, projs, points


@dataclass(frozen=True, slots=True)
class ServoState:
    """The servo's memory: the last joint setpoint and joint velocity (None: restart from the
    measured position, at rest) and the target's last position, time and smoothed velocity
    (for the velocity feed-forward)."""

    setpoint: np.ndarray | None = None
    last_target: np.ndarray | None = None
    last_t: float = 0.0
    velocity: np.ndarray | None = None
    joint_velocity: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class MotionCommand:
    """Joint setpoints for this cycle (None: hold, send nothing); whether the joints' speed or
    acceleration limits held them back (the servo lags: reported, never exceeded) and by how
    far the commanded focus is behind the goal (mm)."""

    setpoint: np.ndarray | None
    speed_limited: bool = False
    lag_mm: float = 0.0


def servo(
    state: ServoState,
    est: TargetEstimate,
    q_actual: np.ndarray,
    kin: Kinematics,
    vmax: np.ndarray,
    gain: float,
    dt: float,
    following: bool,
    t: float = 0.0,
    lead_s: float = 0.0,
    smoothing: float = 0.3,
    amax: np.ndarray | None = None,
    predicted: np.ndarray | None = None,
    goal_velocity: np.ndarray | None = None,
) -> tuple[ServoState, MotionCommand]:
    """One step of the visual servo: move the focus toward the target.

    It follows ``est.follow``: the target, or while a plane is re-acquiring, what the other
    planes still see. The goal is ``predicted`` (the breathing-pattern forecast across the
    capture-to-motion latency, :mod:`niuts_daemon.tracking.forecast`) when given, else the target
    ``lead_s`` ahead on its smoothed velocity. The joints move a fraction ``gain`` of the way
    to the goal's joint solution per cycle, as a joint velocity that never exceeds the speed
    limit ``vmax``, changes by at most ``amax * dt`` per cycle, and is never more than the
    joint can brake from within the distance left (so it does not overshoot and ring: ringing
    blurs the images, NF5). A fast breath can outrun the axes: the servo then lags and says so
    (``speed_limited``, ``lag_mm``) rather than command the impossible. Whenever it is not
    following a trusted target it forgets everything, so it restarts from the measured
    position. Raises Unreachable if the goal needs a joint outside its range.

    ``goal_velocity`` (mm/s, base frame; the predicted target velocity): fed forward, so that
    the joints move with the goal and ``gain`` corrects only the error (without it, a goal
    moving at v leaves a lag of v dt (1 - gain) / gain: 2 mm at 20 mm/s, 15 frames/s, gain 0.4).
    The braking cap then applies to the motion relative to the goal.
    """
    if not following or est.follow is None:
        return ServoState(), MotionCommand(None)
    target = np.asarray(est.follow, dtype=float)
    vel = state.velocity
    if state.last_target is not None and t > state.last_t:
        raw = (target - state.last_target) / (t - state.last_t)
        vel = raw if vel is None else (1 - smoothing) * vel + smoothing * raw
    if predicted is not None:
        goal = np.asarray(predicted, dtype=float)
    else:
        goal = target + (vel * lead_s if vel is not None else 0.0)
    base = state.setpoint if state.setpoint is not None else np.asarray(q_actual, dtype=float)
    v_prev = state.joint_velocity if state.joint_velocity is not None else np.zeros_like(base)
    q_goal = kin.solve_focus(goal, base)
    dt = max(dt, 1e-6)
    ff = np.zeros_like(base)
    if goal_velocity is not None:  # the goal's own motion, in joint space, one cycle on
        ff = (kin.solve_focus(goal + np.asarray(goal_velocity, dtype=float) * dt, q_goal) - q_goal) / dt
    v_want = ff + gain * (q_goal - base) / dt
    v = np.clip(v_want, -vmax, vmax)
    if amax is not None:
        v = np.clip(v, v_prev - amax * dt, v_prev + amax * dt)
        # no faster than it can still stop from within the distance left, in whole cycles: the
        # steps v dt + (v - a dt) dt + ... never exceed v^2 / 2a + v dt, so v^2 / 2a + v dt <= d
        # suffices; but it cannot shed more than amax * dt of speed in one cycle either
        # (relative to the goal's own motion, when that is fed forward)
        d = np.abs(q_goal - base)
        stop = amax * (np.sqrt(dt * dt + 2.0 * d / amax) - dt)
        cap = np.maximum(stop, np.abs(v_prev - ff) - amax * dt)
        v = ff + np.clip(v - ff, -cap, cap)
        v = np.clip(v, -vmax, vmax)
    limited = bool(np.any(np.abs(v - v_want) > 1e-6 * (1.0 + np.abs(v_want))))
    q = base + v * dt
    kin.check(q)
    lag = 0.0
    if limited:
        lag = float(np.linalg.norm(kin.forward(q)[:3, 3] - kin.forward(q_goal)[:3, 3]))
    return ServoState(q, target, t, vel, v), MotionCommand(q, limited, lag)


def aim(est: TargetEstimate, offset_mm) -> TargetEstimate:
    """The estimate re-aimed at a treatment spot ``offset_mm`` from the tracked target (base
    frame): the servo error is then the focus's distance from the spot."""
    if offset_mm is None or est.target_mm is None:
        return est
    off = np.asarray(offset_mm, dtype=float)
    return dataclasses.replace(
        est,
        target_mm=est.target_mm + off,
        error_mm=None if est.error_mm is None else est.error_mm + off,
        follow_mm=None if est.follow_mm is None else est.follow_mm + off,
    )


def power_request(
    planned_level: float,
    est: TargetEstimate,
    limit_mm: float,
    full_fraction: float = 0.5,
    recent: tuple[float | None, ...] = (),
) -> float:
    """The level asked of safety: the paper's solution 2-1, HIFU power controlled by the servo
    error. The plan's level while the error is within ``full_fraction`` of the limit, scaled
    down linearly to zero at the limit, zero beyond it or when the error is unknown::

        level = planned * clip((limit - e) / (limit - full_fraction * limit), 0, 1)

    A planned level outside the calibrated range [0, 1], NaN or inf is rejected (ValueError),
    never clamped: a plan that asks for the impossible is a bad plan, not a small one.

    ``recent``: the errors of the previous cycles (the settle window); the largest counts.
    The error is :attr:`TargetEstimate.worst_error_mm`."""
    if (
        isinstance(planned_level, bool)
        or not isinstance(planned_level, (int, float))
        or not math.isfinite(planned_level)
        or not 0.0 <= planned_level <= 1.0
    ):
        raise ValueError(f"planned level {planned_level!r} is outside the calibrated range [0, 1]")
    if not (math.isfinite(limit_mm) and limit_mm > 0 and 0.0 <= full_fraction < 1.0):
        raise ValueError(f"bad power law: limit {limit_mm!r} mm, full-power fraction {full_fraction!r}")
    e = est.worst_error_mm
    if e is None or not np.isfinite(e) or e >= limit_mm:
        return 0.0
    for r in recent:  # the last cycles' errors (settling): the worst of them counts, an unknown one is no power
        if r is None or not np.isfinite(r) or r >= limit_mm:
            return 0.0
        e = max(e, r)
    full = full_fraction * limit_mm
    if e <= full:
        return float(planned_level)
    return float(planned_level * (limit_mm - e) / (limit_mm - full))


__all__ = [
    "PlaneGeom",
    "TargetEstimate",
    "locate",
    "ServoState",
    "MotionCommand",
    "servo",
    "power_request",
    "Unreachable",
    "aim",
    "plane_error",
]
