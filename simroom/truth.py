"""The room's own forward model: where the robot really is, computed without the daemon's code.

The room renders the images for the robot's actual pose and logs the focus's true position;
if it used the daemon's kinematics and calibration chain for that, a bug there would move the
room's world with it and could never show in the end-to-end test. So the room computes the
pose here, written independently and by a different method:

* **XYZ stage**: the end-effector is the joint vector itself, no rotation.
* **5-DOF parallel-link robot** (breast paper, eq. 1-4, Table 3): the daemon solves the
  mechanism in closed form (circle intersection); here the paper's *inverse* equations are
  inverted numerically. With J3 and J4 the joint A is fixed (eq. 1 read backwards:
  A = (J3, sqrt(l4^2 - (J3 - J4)^2))), and for a beam angle theta the focus follows from eq. 2
  (with A_z's ``y`` read as ``z``, the printed typo) and J5 from eq. 3-4. What remains is one
  equation in theta, J5(theta) = J5, whose roots are bracketed on a grid and bisected; the
  root in the working assembly mode (link A-C turning toward C-B clockwise, which holds the
  upright beam) is the pose.
* The end-effector frame is built from elementary rotations: R = Rz(phi) . Ry(90 deg - theta)
  puts its z axis along the beam and its y axis along the mechanism's y.

Pure numpy; imports nothing of the daemon but its configuration models.
"""

from __future__ import annotations

import math

import numpy as np

from niuts_daemon.config import Config, RobotConfig

_THETA_GRID = np.radians(np.linspace(-90.0, 270.0, 1441))  # 0.25 deg: finer than any two roots lie apart


def rot_z(deg: float) -> np.ndarray:
    """4x4 rotation about z by ``deg``."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = np.eye(4)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    return m


def rot_y(deg: float) -> np.ndarray:
    """4x4 rotation about y by ``deg``."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = np.eye(4)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = c, s, -s, c
    return m


def translation(p) -> np.ndarray:
    """4x4 translation by ``p`` (mm)."""
    m = np.eye(4)
    m[:3, 3] = p
    return m


class FiveDofTruth:
    """Forward kinematics of the 5-DOF parallel-link robot by numerical inversion of the paper's IK."""

    def __init__(self, robot: RobotConfig):
        d = robot.five_dof
        self.l1, self.l2, self.l3, self.l4, self.l5 = d.l1, d.l2, d.l3, d.l4, d.l5
        self.r = math.sqrt(d.fx**2 + d.fy**2)  # |F - A|
        self.fac = math.atan2(d.fy, d.fx)  # the angle FAC, tan FAC = fy / fx
        self.omega = math.radians(d.omega_deg)

    def _j5(self, ax: float, az: float, theta):
        """J5 by eq. 3-4 and 1 for beam angles ``theta`` (rad, array or float) with A fixed: NaN
        where the mechanism cannot close or leaves the working mode (B at or below the rail:
        J5 sees only B_z squared; or link A-C turning from C-B the other way)."""
        a = theta - self.omega
        cx, cz = ax + self.l1 * np.cos(a), az + self.l1 * np.sin(a)  # eq. 4
        bx = ax + self.l3
        with np.errstate(invalid="ignore"):
            bz = cz - np.sqrt(self.l2**2 - (bx - cx) ** 2)  # eq. 3
            j5 = bx - np.sqrt(self.l5**2 - bz**2)  # eq. 1
        turn = (cx - ax) * (bz - cz) - (cz - az) * (bx - cx)
        return np.where((bz > 0) & (turn < 0), j5, np.nan)

    def pose(self, q) -> tuple[float, float, float, float, float]:
        """(theta deg, x, y, z mm, phi deg) for joints q = (J1 deg, J2..J5 mm); ValueError when none."""
        phi, y, j3, j4, j5 = (float(v) for v in q)
        if not 0 < j3 - j4 < self.l4 or not 0 < j3 + self.l3 - j5 < self.l5:
            # eq. 1's branch: each slider J4, J5 on the rail behind its joint (A, B), within reach
            raise ValueError(f"joints {list(q)} are not of eq. 1's branch (J4 behind A, J5 behind B, within reach)")
        ax, az = j3, math.sqrt(self.l4**2 - (j3 - j4) ** 2)

        def g(theta: float) -> float:  # the same as _j5, for one angle, in plain floats (bisection)
            a = theta - self.omega
            cx, cz = ax + self.l1 * math.cos(a), az + self.l1 * math.sin(a)
            bx = ax + self.l3
            rise2 = self.l2**2 - (bx - cx) ** 2
            if rise2 < 0:
                return math.nan
            bz = cz - math.sqrt(rise2)
            if bz <= 0 or bz >= self.l5 or (cx - ax) * (bz - cz) - (cz - az) * (bx - cx) >= 0:
                return math.nan
            return bx - math.sqrt(self.l5**2 - bz**2) - j5

        ts, gs = _THETA_GRID, self._j5(ax, az, _THETA_GRID) - j5
        fin = np.isfinite(gs)
        # where the mechanism stops closing between two samples (link C-B level, the branch
        # point of eq. 3) a root can sit right at the edge: sample the edge itself too
        edges = []
        for i in np.flatnonzero(fin[:-1] != fin[1:]):
            inside, outside = (ts[i], ts[i + 1]) if fin[i] else (ts[i + 1], ts[i])
            for _ in range(48):
                mid = 0.5 * (inside + outside)
                inside, outside = (mid, outside) if math.isfinite(g(mid)) else (inside, mid)
            edges.append(inside)
        if edges:
            ts = np.concatenate([ts, edges])
            order = np.argsort(ts)
            ts, gs = ts[order], np.concatenate([gs, [g(t) for t in edges]])[order]
        ok = np.isfinite(gs[:-1]) & np.isfinite(gs[1:]) & ((gs[:-1] < 0) != (gs[1:] < 0))
        brackets = [(float(ts[i]), float(ts[i + 1]), float(gs[i])) for i in np.flatnonzero(ok)]
        if len(brackets) != 1:
            what = "no pose" if not brackets else f"{len(brackets)} poses (singular)"
            raise ValueError(f"joints {list(q)} fit {what} of the working mode")
        lo, hi, glo = brackets[0]
        for _ in range(48):  # bisection: 0.25 deg / 2^48, far below a nanoradian
            mid = 0.5 * (lo + hi)
            gm = g(mid)
            if (gm < 0) == (glo < 0):
                lo, glo = mid, gm
            else:
                hi = mid
        theta = 0.5 * (lo + hi)
        ang = theta - self.omega + self.fac
        x, z = ax + self.r * math.cos(ang), az + self.r * math.sin(ang)  # eq. 2, read backwards
        return math.degrees(theta), x, y, z, phi

    def ee_pose(self, q) -> np.ndarray:
        """4x4 pose of the end-effector (origin at the focus, z along the beam) in the base frame."""
        theta, x, y, z, phi = self.pose(q)
        return rot_z(phi) @ translation((x, y, z)) @ rot_y(90.0 - theta)


class XyzTruth:
    """The Cartesian stage: the end-effector sits at the joint values, unrotated."""

    def __init__(self, robot: RobotConfig):
        self.n = len(robot.joints)

    def ee_pose(self, q) -> np.ndarray:
        """4x4 pose of the end-effector in the base frame."""
        return translation([float(v) for v in q])


class TruthRobot:
    """The room's model of the robot: end-effector pose and focus position for joint values."""

    def __init__(self, robot: RobotConfig):
        self._model = FiveDofTruth(robot) if robot.model == "five_dof_parallel" else XyzTruth(robot)
        self.focus_in_ee = np.append(np.asarray(robot.focus_in_ee_mm, dtype=float), 1.0)

    def ee_pose(self, q) -> np.ndarray:
        """4x4 pose of the end-effector in the base frame for joint values q."""
        return self._model.ee_pose(q)

    def focus(self, q) -> np.ndarray:
        """The HIFU focus in the base frame, mm."""
        return (self.ee_pose(q) @ self.focus_in_ee)[:3]


def offset(mm, deg) -> np.ndarray:
    """4x4 rigid offset: a rotation vector ``deg`` (axis times angle, deg; Rodrigues' formula) then ``mm``."""
    v = np.radians(np.asarray(deg, dtype=float))
    angle = float(np.linalg.norm(v))
    m = np.eye(4)
    if angle > 0:
        k = v / angle
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        m[:3, :3] = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)
    m[:3, 3] = np.asarray(mm, dtype=float)
    return m


def true_probe_to_ee(cfg: Config) -> np.ndarray:
    """Where the probe really sits on the end-effector: the typed-in pose times ``[sim.chain_error]``'s offset."""
    e = cfg.sim.chain_error
    return np.array(cfg.imaging.probe_to_ee, dtype=float) @ offset(e.probe_to_ee_mm, e.probe_to_ee_deg)


def true_image_to_probe(cfg: Config, plane: int) -> np.ndarray:
    """Where plane ``plane``'s image really is in the probe frame (typed-in pose times its offset)."""
    e = cfg.sim.chain_error
    nominal = np.array(cfg.imaging.planes[plane].image_to_probe, dtype=float)
    return nominal @ offset(e.image_to_probe_mm, e.image_to_probe_deg)


def image_to_ee(cfg: Config, plane: int) -> np.ndarray:
    """The TRUE pose of plane ``plane``'s image frame in the end-effector frame: probe_to_ee . image_to_probe.

    The typed-in matrices with ``[sim.chain_error]`` applied: the room renders with the true
    chain while the daemon maps with the typed-in one (or a calibrated file), so a chain error
    shows in the room's ground truth. With the error at zero (the default) the two agree.
    """
    return np.einsum("ij,jk->ik", true_probe_to_ee(cfg), true_image_to_probe(cfg, plane))
