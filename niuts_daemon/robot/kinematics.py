"""Kinematic models: joint values <-> end-effector pose. Pure, two-way, limit-checked.

A model is anything with the :class:`Kinematics` interface, chosen by ``robot.model``; a new
robot is one new class registered in :data:`MODELS`. Lengths are mm, angles degrees.

* :class:`XyzStage`: the NIUTS bed-type system, a Cartesian stage.
* :class:`niuts_daemon.robot.five_dof.FiveDofParallel`: the 5-DOF parallel-link HIFU robot of the
  breast paper (eq. 1-4, Tables 2 and 3).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from niuts_daemon.config import JointLimit, RobotConfig
from niuts_daemon.robot import five_dof
from niuts_daemon.robot.limits import JointLimits


class Kinematics(Protocol):
    """A robot's kinematics."""

    joint_names: tuple[str, ...]

    def forward(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the end-effector in the base frame for joint values q."""

    def solve_focus(self, focus_base: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """Joint values putting the HIFU focus at ``focus_base`` (mm), keeping q_ref's beam
        orientation. Raises Unreachable, never returns a non-finite or out-of-range value."""

    def check(self, q: np.ndarray) -> None:
        """Raise Unreachable when any joint value is non-finite or outside its range."""


class XyzStage:
    """The NIUTS bed-type system: a Cartesian stage, joints X, Y, Z = end-effector position."""

    def __init__(self, robot: RobotConfig):
        self.limits = JointLimits(robot)
        self.joint_names = self.limits.names
        if len(self.joint_names) != 3:
            raise ValueError(f"xyz_stage needs 3 joints, got {self.joint_names}")
        self.focus_in_ee = np.asarray(robot.focus_in_ee_mm, dtype=float)

    def forward(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the end-effector in the base frame: the identity moved to q (X, Y, Z mm)."""
        m = np.eye(4)
        m[:3, 3] = q
        return m

    def solve_focus(self, focus_base: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """Joint values (mm) putting the HIFU focus at ``focus_base`` (mm); the stage does not
        rotate, so q_ref is not needed. Raises Unreachable outside the joints' ranges."""
        q = np.asarray(focus_base, dtype=float) - self.focus_in_ee
        self.check(q)
        return q

    def check(self, q: np.ndarray) -> None:
        """Raise Unreachable when any joint value is non-finite or outside its range."""
        self.limits.check(q)


def xyz_robot() -> RobotConfig:
    """A Cartesian stage with the linear axes' 45.2 mm/s, focus at the end-effector origin."""
    joints = [JointLimit(name=n, min=-100.0, max=100.0, max_speed=45.2) for n in "XYZ"]
    return RobotConfig(model="xyz_stage", joints=joints, home=[0.0, 0.0, 0.0], focus_in_ee_mm=[0.0, 0.0, 0.0])


MODELS: dict[str, Callable[[RobotConfig], Kinematics]] = {
    "xyz_stage": XyzStage,
    "five_dof_parallel": five_dof.FiveDofParallel,
}
DEFAULT_ROBOTS = {"five_dof_parallel": five_dof.robot, "xyz_stage": xyz_robot}  # built-in robots, for the CLI


def build(robot: RobotConfig) -> Kinematics:
    """The kinematic model named by the configuration."""
    return MODELS[robot.model](robot)
