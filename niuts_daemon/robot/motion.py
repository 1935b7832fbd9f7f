"""The robot's motions outside tracking: their paths, checked before anything moves, and the
running motion the cycle steps. Pure (the cycle passes the time and the measured joints in).

* :func:`home`: every joint in a straight line (joint space) to ``robot.home``;
* :func:`jog`: one joint by a distance, or the focus along a base axis (x, y, z) with the beam's
  orientation kept;
* :func:`move`: to a pose, a straight line in the model's pose coordinates: (theta, x, y, z,
  phi) for ``five_dof_parallel`` (as ``niuts robot ik``), the focus (x, y, z) for ``xyz_stage``;
* :func:`rotate`: the beam about the fixed focus, by J1 (``phi``: the mechanism turns about the
  base z, its x and y following) or by the beam angle ``theta`` (5-DOF only);
* a scan is a focus jog at a given speed (the operations record it).

Every path is sampled (about every :data:`SAMPLE_STEP` mm or degree) and each sample must pass
the model's inverse kinematics and joint ranges (a joint-space path on the 5-DOF robot: its
forward and inverse kinematics too, which refuse singular poses and the other assembly mode).
The first failure is :class:`~niuts_daemon.errors.Unreachable`, naming the joint and its limit
and how far along the path it is. Then :mod:`niuts_daemon.robot.trajectory` times the path.

:class:`Motion` is the running motion: each cycle :meth:`Motion.step` gives the setpoints (the
trajectory at that time, then the goal), until every joint is within :data:`TOLERANCE` of the
goal (done) or ``settle_s`` past the trajectory's end (failed: a timeout, which the cycle latches).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from niuts_daemon.config import RobotConfig
from niuts_daemon.errors import Unreachable
from niuts_daemon.robot import trajectory
from niuts_daemon.robot.five_dof import FiveDofParallel
from niuts_daemon.robot.kinematics import Kinematics

#: path sampling for the reachability check, mm or degrees along the path (at most MAX_SAMPLES)
SAMPLE_STEP = 0.5
MAX_SAMPLES = 400
#: the goal is reached when every joint is this close to it, mm or degrees
TOLERANCE = 0.05
#: time allowed past the trajectory's end for the axes to reach the goal: SETTLE_S + 20 % of the motion
SETTLE_S = 2.0

AXES = {"x": 0, "y": 1, "z": 2}
KINDS = ("home", "jog", "move", "rotate", "scan")
TERMINAL = ("done", "failed", "stopped")

Path = Callable[[float], np.ndarray]


@dataclass(frozen=True)
class Planned:
    """A checked path: its kind, the goal as the operator gave it, the path, its length (in
    its own unit: mm of the focus, degrees, or the largest joint travel) and that unit."""

    kind: str
    goal: dict
    path: Path
    length: float
    unit: str


def _focus(robot: RobotConfig, kin: Kinematics, q: np.ndarray) -> np.ndarray:
    return (kin.forward(q) @ np.append(np.asarray(robot.focus_in_ee_mm, dtype=float), 1.0))[:3]


def _joint_line(kin: Kinematics, q0: np.ndarray, q1: np.ndarray) -> Path:
    dq = q1 - q0

    def path(s: float) -> np.ndarray:
        q = q0 + s * dq
        kin.check(q)
        if isinstance(kin, FiveDofParallel):  # a straight line in joint space may cross a singular or foreign pose
            kin.inverse(kin.pose(q))
        return q

    return path


def home(robot: RobotConfig, kin: Kinematics, q0: np.ndarray) -> Planned:
    """Every joint to ``robot.home`` along a straight line in joint space."""
    q1 = np.asarray(robot.home, dtype=float)
    goal = dict(zip(kin.joint_names, (float(v) for v in q1), strict=True))
    return Planned("home", goal, _joint_line(kin, q0, q1), float(np.max(np.abs(q1 - q0))), "joint units")


def jog(robot: RobotConfig, kin: Kinematics, q0: np.ndarray, axis: str, distance: float) -> Planned:
    """One joint (by its name) by ``distance``, or the focus by ``distance`` mm along the base
    axis ``x``, ``y`` or ``z`` with the beam's orientation kept."""
    if not math.isfinite(distance):
        raise Unreachable(f"jog distance {distance!r} is not finite")
    if axis in kin.joint_names:
        j = kin.joint_names.index(axis)
        q1 = q0.copy()
        q1[j] += distance
        return Planned("jog", {"axis": axis, "distance": distance}, _joint_line(kin, q0, q1), abs(distance), "joint")
    if axis not in AXES:
        raise Unreachable(f"jog axis {axis!r}: a joint ({', '.join(kin.joint_names)}) or the focus's x, y or z")
    d = np.zeros(3)
    d[AXES[axis]] = distance
    return _focus_line(robot, kin, q0, d, "jog", {"axis": axis, "distance": distance})


def _focus_line(robot: RobotConfig, kin: Kinematics, q0: np.ndarray, d: np.ndarray, kind: str, goal: dict) -> Planned:
    f0 = _focus(robot, kin, q0)
    q_ref = q0.copy()

    def path(s: float) -> np.ndarray:
        return kin.solve_focus(f0 + s * d, q_ref)

    return Planned(kind, goal, path, float(np.linalg.norm(d)), "mm")


def move(robot: RobotConfig, kin: Kinematics, q0: np.ndarray, pose: list[float]) -> Planned:
    """To ``pose``: (theta, x, y, z, phi) for the 5-DOF robot, a straight line in those
    coordinates; the focus (x, y, z) for the stage, a straight line of the focus."""
    vals = [float(v) for v in pose]
    if not all(math.isfinite(v) for v in vals):
        raise Unreachable(f"pose {vals} is not finite")
    if isinstance(kin, FiveDofParallel):
        if len(vals) != 5:
            raise Unreachable(f"{robot.model}: a pose is 5 values (theta, x, y, z, phi), got {len(vals)}")
        p0 = kin.pose(q0)
        p1 = np.asarray(vals)
        inverse = kin.inverse

        def path(s: float) -> np.ndarray:
            return inverse(p0 + s * (p1 - p0))

        length = float(max(np.linalg.norm(p1[1:4] - p0[1:4]), abs(p1[0] - p0[0]), abs(p1[4] - p0[4])))
        goal = dict(zip(("theta", "x", "y", "z", "phi"), vals, strict=True))
        return Planned("move", goal, path, length, "mm or deg")
    if len(vals) != 3:
        raise Unreachable(f"{robot.model}: a pose is the focus x, y, z (3 values), got {len(vals)}")
    d = np.asarray(vals) - _focus(robot, kin, q0)
    return _focus_line(robot, kin, q0, d, "move", dict(zip("xyz", vals, strict=True)))


def rotate(robot: RobotConfig, kin: Kinematics, q0: np.ndarray, angle_deg: float, about: str = "phi") -> Planned:
    """The beam about the fixed focus by ``angle_deg``: ``phi`` (J1, the mechanism's x and y
    following so that the focus stays) or ``theta`` (the beam angle in the mechanism plane)."""
    if not isinstance(kin, FiveDofParallel):
        raise Unreachable(
            f"{robot.model} cannot turn the beam: it has no rotary joint (rotate needs five_dof_parallel)"
        )
    if about not in ("phi", "theta"):
        raise Unreachable(f"rotate about {about!r}: phi (J1) or theta (the beam angle)")
    if not math.isfinite(angle_deg):
        raise Unreachable(f"rotate angle {angle_deg!r} is not finite")
    theta, x, y, z, phi = (float(v) for v in kin.pose(q0))
    inverse = kin.inverse
    if about == "theta":

        def path(s: float) -> np.ndarray:
            return inverse((theta + s * angle_deg, x, y, z, phi))

    else:
        p = math.radians(phi)
        fb = (math.cos(p) * x - math.sin(p) * y, math.sin(p) * x + math.cos(p) * y)  # the focus in the base frame

        def path(s: float) -> np.ndarray:
            ph = phi + s * angle_deg
            r = math.radians(ph)
            mx = math.cos(r) * fb[0] + math.sin(r) * fb[1]
            my = -math.sin(r) * fb[0] + math.cos(r) * fb[1]
            return inverse((theta, mx, my, z, ph))

    return Planned("rotate", {"about": about, "angle_deg": angle_deg}, path, abs(angle_deg), "deg")


def plan(planned: Planned, vmax: np.ndarray, amax: np.ndarray, speed: float | None = None) -> trajectory.Trajectory:
    """Check every sample of the path (Unreachable naming where along it, and the joint), then
    time it within the joints' limits (and ``speed``, in the path's own unit per second)."""
    try:
        planned.path(1.0)
    except Unreachable as exc:
        raise Unreachable(f"{planned.kind}: the goal is unreachable: {exc}") from None
    n = int(min(MAX_SAMPLES, max(16, math.ceil(planned.length / SAMPLE_STEP))))
    s = np.linspace(0.0, 1.0, n + 1)
    qs = []
    for x in s:
        try:
            qs.append(np.asarray(planned.path(float(x)), dtype=float))
        except Unreachable as exc:
            raise Unreachable(f"{planned.kind}: unreachable {x * 100:.0f} % of the way: {exc}") from None
    path_speed = speed / planned.length if speed is not None and planned.length > 0 else None
    return trajectory.time_scale(planned.path, np.array(qs), vmax, amax, path_speed)


@dataclass
class Motion:
    """A motion being carried out: the cycle calls :meth:`step` once per cycle."""

    kind: str
    goal: dict
    traj: trajectory.Trajectory
    joint_names: tuple[str, ...]
    tolerance: float = TOLERANCE
    phase: str = "pending"  # pending, moving, settling, done, failed, stopped
    why: str = ""
    t0: float | None = None
    elapsed_s: float = 0.0
    q: np.ndarray | None = None  # the joints as last measured
    extra: dict = field(default_factory=dict)

    @property
    def settle_s(self) -> float:
        """How long past the trajectory's end the axes have to reach the goal, s."""
        return SETTLE_S + 0.2 * self.traj.duration

    @property
    def finished(self) -> bool:
        """Done, failed or stopped: nothing more is commanded."""
        return self.phase in TERMINAL

    def end(self, phase: str, why: str) -> None:
        """End the motion (``failed`` or ``stopped``) with the reason; the axes hold where they are."""
        if not self.finished:
            self.phase, self.why = phase, why

    def step(self, t: float, q: np.ndarray) -> tuple[np.ndarray | None, str | None]:
        """The setpoints at time t with the joints measured at q: (setpoints or None, a fault's
        detail when the motion timed out). Unreachable (mid-path) propagates to the cycle."""
        if self.finished:
            return None, None
        self.q = np.asarray(q, dtype=float).copy()
        if self.t0 is None:
            self.t0 = t
        self.elapsed_s = t - self.t0
        T = self.traj.duration
        if self.elapsed_s < T:
            self.phase = "moving"
            return self.traj.at(self.elapsed_s), None
        self.phase = "settling"
        off = np.abs(self.q - self.traj.goal)
        if np.all(off <= self.tolerance):
            self.phase = "done"
            return self.traj.goal.copy(), None
        if self.elapsed_s > T + self.settle_s:
            j = int(np.argmax(off))
            self.end(
                "failed",
                f"{self.kind} timed out: joint {self.joint_names[j]} at {self.q[j]:.3f}, goal "
                f"{self.traj.goal[j]:.3f} (tolerance {self.tolerance:g}) {self.elapsed_s:.1f} s after the start",
            )
            return None, self.why
        return self.traj.goal.copy(), None

    def status(self) -> dict:
        """Kind, goal, phase, progress (0..1), times, the joints and the goal joints."""
        T = self.traj.duration
        progress = 1.0 if self.phase == "done" else (min(1.0, self.elapsed_s / T) if T > 0 else 0.0)
        d = {
            "kind": self.kind,
            "goal": self.goal,
            "phase": self.phase,
            "progress": round(progress, 3),
            "elapsed_s": round(self.elapsed_s, 3),
            "duration_s": round(T, 3),
            "goal_joints": dict(zip(self.joint_names, (float(v) for v in self.traj.goal), strict=True)),
            "q": None if self.q is None else dict(zip(self.joint_names, (float(v) for v in self.q), strict=True)),
            **self.extra,
        }
        if self.why:
            d["why"] = self.why
        return d
