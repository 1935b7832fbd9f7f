"""The 5-DOF parallel-link HIFU robot of Tang et al. (breast paper, section 3.1, eq. 1-4,
Tables 2 and 3): inverse kinematics as published (with eq. 2's typo fixed) and a closed-form
forward kinematics.

J1 (deg) turns the whole mechanism about the base z axis, J2 (mm) moves it along y, and three
sliders J3, J4, J5 (mm) on one rail (z = 0 of the mechanism plane) drive the transducer holder
in the x-z plane through two Scott-Russell linkages (joints A and B stay straight above J3 and
J3' = J3 + l3; links J3-J34 and J3'-J35 of l4/2 and l5/2 hold the midpoints of A-J4 and B-J5).

The output is the paper's pose (theta, x, y, z, phi): the focus F = (x, y, z) in the mechanism
frame (the base frame turned by phi = J1 about z) and the beam angle theta in its x-z plane
(deg, from +x toward +z; 90 = straight up). Inverse kinematics, with r = |(fx, fy)| and
beta = atan2(fy, fx) (the angle FAC)::

    A = (x - r cos(theta - Omega + beta), z - r sin(theta - Omega + beta))   # eq. 2
    C = A + l1 (cos(theta - Omega), sin(theta - Omega))                      # eq. 4
    B = (A_x + l3, C_z - sqrt(l2^2 - (B_x - C_x)^2))                          # eq. 3
    J = (phi, y, A_x, A_x - sqrt(l4^2 - A_z^2), B_x - sqrt(l5^2 - B_z^2))     # eq. 1

Eq. 2 as printed writes ``y`` in A_z; A, C and F all lie in the x-z plane, so it must be ``z``,
which is what is used here (the check: with ``y`` the IK would depend on the y slide, and
forward(inverse(pose)) would miss the pose by y - z in height).

Forward kinematics: A = (J3, sqrt(l4^2 - (J3 - J4)^2)), B = (J3 + l3, sqrt(l5^2 - (B_x - J5)^2)),
C the intersection of the circles |C - A| = l1 and |C - B| = l2 in the assembly mode below,
theta = angle(C - A) + Omega, F = A + r (cos(theta - Omega + beta), sin(theta - Omega + beta)).

Two assembly modes share the same joint values (C on either side of the line AB). The model
uses the one containing the upright beam (theta = 90, link A-C level), where
(C - A) x (B - C) < 0; a pose that needs the other mode, or lies within ``min_singularity_deg``
of the switch between them (A, C, B aligned, where the holder's angle is lost), is refused, as
is one with a Scott-Russell link (A-J4, B-J5) that close to lying on the rail or standing
upright (where its slider loses control of the height), or with link C-B that close to level
(the branch point of eq. 3's square root). So are poses with A or B below the rail, a square root of a negative, and any joint outside
its range: :class:`Unreachable` with the reason, never a NaN command.

The end-effector frame has its origin at the focus F, z along the beam and y along the
mechanism's y, so the focus in the end-effector frame is (0, 0, 0).
"""

from __future__ import annotations

import math

import numpy as np

from niuts_daemon.config import FiveDofDesign, JointLimit, RobotConfig
from niuts_daemon.errors import Unreachable
from niuts_daemon.robot.limits import JointLimits

POSE = ("theta", "x", "y", "z", "phi")


class FiveDofParallel:
    """The :class:`niuts_daemon.robot.kinematics.Kinematics` of the 5-DOF parallel-link robot."""

    def __init__(self, robot: RobotConfig):
        self.limits = JointLimits(robot)
        self.joint_names = self.limits.names
        if len(self.joint_names) != 5:
            raise ValueError(f"five_dof_parallel needs 5 joints (J1..J5), got {self.joint_names}")
        if any(abs(v) > 1e-9 for v in robot.focus_in_ee_mm):
            raise ValueError(
                "five_dof_parallel puts its end-effector frame at the focus F: focus_in_ee_mm must be [0, 0, 0]"
            )
        d = robot.five_dof
        self.d = d
        self.r = math.hypot(d.fx, d.fy)
        self.beta = math.atan2(d.fy, d.fx)
        self.omega = math.radians(d.omega_deg)
        self.min_sin = math.sin(math.radians(d.min_singularity_deg))
        self.max_sin = math.cos(math.radians(d.min_singularity_deg))

    # -- the paper's pose <-> joints ------------------------------------------------------
    def inverse(self, pose, check_limits: bool = True) -> np.ndarray:
        """Joint values (J1 deg, J2..J5 mm) for the pose (theta deg, x, y, z mm, phi deg)."""
        vals = [float(v) for v in pose]
        if len(vals) != 5:
            raise Unreachable(f"a pose is 5 values (theta, x, y, z, phi), got {len(vals)}")
        for name, v in zip(POSE, vals, strict=True):
            if not math.isfinite(v):
                raise Unreachable(f"pose {name} is {v!r}")
        theta, x, y, z, phi = vals
        d = self.d
        a = math.radians(theta) - self.omega
        ax = x - self.r * math.cos(a + self.beta)
        az = z - self.r * math.sin(a + self.beta)
        cx, cz = ax + d.l1 * math.cos(a), az + d.l1 * math.sin(a)
        bx = ax + d.l3
        dbc = bx - cx
        if abs(dbc) > d.l2:
            raise Unreachable(f"link C-B cannot reach: |B_x - C_x| = {abs(dbc):.3f} mm > l2 = {d.l2:g} mm (eq. 3)")
        rise = math.sqrt(d.l2**2 - dbc**2)
        if rise / d.l2 < self.min_sin:  # link C-B level: the square root of eq. 3 at its branch point
            raise Unreachable(
                f"link C-B would be within {d.min_singularity_deg:g} deg of level (C {rise:.3f} mm above B): singular"
            )
        bz = cz - rise
        if az <= 0 or bz <= 0:
            raise Unreachable(
                f"joint {'A' if az <= 0 else 'B'} would be at or below the slider rail "
                f"(A_z = {az:.3f} mm, B_z = {bz:.3f} mm)"
            )
        if az >= d.l4 or bz >= d.l5:
            raise Unreachable(
                f"link {'A-J4' if az >= d.l4 else 'B-J5'} cannot reach: A_z = {az:.3f} mm "
                f"(l4 = {d.l4:g}), B_z = {bz:.3f} mm (l5 = {d.l5:g}) (eq. 1)"
            )
        # a Scott-Russell link lying on the rail or standing upright loses control of the height
        for name, h, length in (("A-J4", az, d.l4), ("B-J5", bz, d.l5)):
            if not self.min_sin <= h / length <= self.max_sin:
                raise Unreachable(
                    f"link {name} would be within {d.min_singularity_deg:g} deg of "
                    f"{'the rail' if h / length < self.min_sin else 'upright'} (height {h:.3f} mm of {length:g}): singular"
                )
        s = ((cx - ax) * (bz - cz) - (cz - az) * (bx - cx)) / (d.l1 * d.l2)  # sin of the angle AC -> CB
        if s > -self.min_sin:
            what = "the other assembly mode" if s > self.min_sin else "a singular configuration (A, C, B aligned)"
            raise Unreachable(f"theta = {theta:.3f} deg at this focus needs {what}: sin(AC, CB) = {-s:.4f}")
        q = np.array([phi, y, ax, ax - math.sqrt(d.l4**2 - az**2), bx - math.sqrt(d.l5**2 - bz**2)])
        if check_limits:
            self.limits.check(q)
        return q

    def pose(self, q) -> np.ndarray:
        """The pose (theta deg, x, y, z mm, phi deg) for joint values q (ranges not checked)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (5,) or not np.all(np.isfinite(q)):
            raise Unreachable(f"joint values must be 5 finite numbers, got {q.tolist()!r}")
        d = self.d
        phi, y, j3, j4, j5 = (float(v) for v in q)
        if abs(j3 - j4) >= d.l4:
            raise Unreachable(f"|J3 - J4| = {abs(j3 - j4):.3f} mm >= l4 = {d.l4:g} mm: joint A cannot be placed")
        bx = j3 + d.l3
        if abs(bx - j5) >= d.l5:
            raise Unreachable(f"|J3 + l3 - J5| = {abs(bx - j5):.3f} mm >= l5 = {d.l5:g} mm: joint B cannot be placed")
        ax, az = j3, math.sqrt(d.l4**2 - (j3 - j4) ** 2)
        bz = math.sqrt(d.l5**2 - (bx - j5) ** 2)
        ux, uz = bx - ax, bz - az
        dist = math.hypot(ux, uz)
        if not abs(d.l1 - d.l2) < dist < d.l1 + d.l2:
            raise Unreachable(f"|A - B| = {dist:.3f} mm: links A-C and C-B cannot meet")
        along = (d.l1**2 - d.l2**2 + dist**2) / (2 * dist)
        h = math.sqrt(max(d.l1**2 - along**2, 0.0))
        ux, uz = ux / dist, uz / dist
        px, pz = ax + along * ux, az + along * uz
        cx, cz = px - h * uz, pz + h * ux
        if (cx - ax) * (bz - cz) - (cz - az) * (bx - cx) > 0:  # the other intersection is this mode's
            cx, cz = px + h * uz, pz - h * ux
        if cz < bz:
            raise Unreachable("joint C would be below B: outside the mechanism's working mode (eq. 3)")
        a = math.atan2(cz - az, cx - ax)
        fx = ax + self.r * math.cos(a + self.beta)
        fz = az + self.r * math.sin(a + self.beta)
        theta = (math.degrees(a + self.omega) + 90.0) % 360.0 - 90.0  # in [-90, 270): the mode lives in (30, 180]
        return np.array([theta, fx, y, fz, phi])

    # -- the Kinematics interface ---------------------------------------------------------
    def forward(self, q) -> np.ndarray:
        """4x4 pose of the end-effector in the base frame for joint values q (J1 deg, J2..J5 mm):
        z along the beam (at theta in the x-z plane), y the base's y, origin at the pose's x, y, z
        (mm), all turned by phi about the base's z."""
        theta, x, y, z, phi = self.pose(q)
        t, p = math.radians(theta), math.radians(phi)
        beam = np.array([math.cos(t), 0.0, math.sin(t)])
        ey = np.array([0.0, 1.0, 0.0])
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = np.cross(ey, beam), ey, beam
        m[:3, 3] = (x, y, z)
        rz = np.eye(4)
        rz[:2, :2] = [[math.cos(p), -math.sin(p)], [math.sin(p), math.cos(p)]]
        return rz @ m

    def solve_focus(self, focus_base, q_ref) -> np.ndarray:
        """Joints putting the focus at ``focus_base`` (base frame) with q_ref's theta and phi."""
        theta, _x, _y, _z, phi = self.pose(q_ref)
        p = math.radians(phi)
        fb = np.asarray(focus_base, dtype=float)
        x = math.cos(p) * fb[0] + math.sin(p) * fb[1]
        y = -math.sin(p) * fb[0] + math.cos(p) * fb[1]
        return self.inverse((theta, x, y, fb[2], phi))

    def check(self, q) -> None:
        """Raise Unreachable when any joint value is non-finite or outside its range."""
        self.limits.check(q)


HOME_POSE = (120.0, 0.0, 0.0, 230.0, 0.0)  # beam 30 deg off upright, focus 230 mm above the rail


def robot() -> RobotConfig:
    """The robot as built: Table 2's ranges and speeds (J1's 200 r/min = 1200 deg/s), Table 3's
    design, home at :data:`HOME_POSE`."""
    joints = [
        JointLimit(name="J1", min=-157.0, max=243.0, max_speed=1200.0),
        JointLimit(name="J2", min=-100.0, max=100.0, max_speed=45.2),
        JointLimit(name="J3", min=-160.0, max=180.0, max_speed=45.2),
        JointLimit(name="J4", min=-230.0, max=110.0, max_speed=45.2),
        JointLimit(name="J5", min=-160.0, max=180.0, max_speed=45.2),
    ]
    bare = RobotConfig.model_construct(
        model="five_dof_parallel",
        five_dof=FiveDofDesign(),
        joints=joints,
        home=[0.0] * 5,
        focus_in_ee_mm=[0.0, 0.0, 0.0],
    )
    home = FiveDofParallel(bare).inverse(HOME_POSE)
    return RobotConfig(
        model="five_dof_parallel", joints=joints, home=[float(v) for v in home], focus_in_ee_mm=[0.0, 0.0, 0.0]
    )
