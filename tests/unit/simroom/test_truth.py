"""The room's own forward model (simroom.truth) against the daemon's kinematics and calibration chain.

The room renders with simroom.truth, written independently from the breast paper's equations
by another method (the paper's inverse kinematics inverted numerically; the daemon solves the
mechanism in closed form). Agreement over random poses means a bug in either shows here, and a
bug in the daemon's cannot hide in the end-to-end test by moving the room's world with it.
"""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.config import load_config
from niuts_daemon.errors import Unreachable
from niuts_daemon.robot import five_dof, kinematics
from niuts_daemon.robot.chain import image_to_ee as daemon_image_to_ee
from simroom import truth
from tests.paths import DEFAULT_CONFIG

ROBOT = five_dof.robot()
KIN = kinematics.build(ROBOT)
TRUTH = truth.TruthRobot(ROBOT)


def test_five_dof_agrees_with_the_daemon_over_random_poses_the_ik_commands():
    rng = np.random.default_rng(12)
    home_pose = KIN.pose(np.asarray(ROBOT.home))
    checked = 0
    for _ in range(2000):
        pose = home_pose + rng.uniform([-60, -60, -90, -60, -180], [60, 60, 90, 60, 180])
        try:
            q = KIN.inverse(pose)
        except Unreachable:
            continue
        checked += 1
        np.testing.assert_allclose(TRUTH.ee_pose(q), KIN.forward(q), atol=1e-9)
        theta, x, y, z, phi = pose  # the focus is (x, y, z) in the mechanism frame, turned by phi = J1
        np.testing.assert_allclose(TRUTH.focus(q), (truth.rot_z(phi) @ [x, y, z, 1.0])[:3], atol=1e-9)
        assert truth.FiveDofTruth(ROBOT).pose(q) == pytest.approx(tuple(pose), abs=1e-9)
    assert checked > 300


def test_five_dof_agrees_with_the_daemon_over_random_joints_of_the_papers_branch():
    rng = np.random.default_rng(7)
    lo = np.array([j.min for j in ROBOT.joints])
    hi = np.array([j.max for j in ROBOT.joints])
    d = ROBOT.five_dof
    checked = 0
    for _ in range(20000):
        q = rng.uniform(lo, hi)
        if not (0 < q[2] - q[3] < d.l4 and 0 < q[2] + d.l3 - q[4] < d.l5):
            continue  # eq. 1's branch: the sliders J4, J5 behind the joints A, B, as the IK puts them
        try:
            expected = KIN.forward(q)
        except Unreachable:
            continue
        checked += 1
        np.testing.assert_allclose(TRUTH.ee_pose(q), expected, atol=1e-9)
        if checked == 400:
            break
    assert checked == 400


def test_five_dof_truth_refuses_joints_it_cannot_place():
    q = np.asarray(ROBOT.home, dtype=float)
    with pytest.raises(ValueError, match="branch"):
        TRUTH.ee_pose(q + [0, 0, 0, 400.0, 0])  # J4 in front of A
    with pytest.raises(ValueError, match="branch"):
        TRUTH.ee_pose(q + [0, 0, 0, -300.0, 0])  # J4 beyond reach of link A-J4


def test_the_xyz_stage_and_the_calibration_chain_agree_with_the_daemon():
    cfg = load_config(DEFAULT_CONFIG)
    assert cfg.robot.model == "xyz_stage"
    kin, tr = kinematics.build(cfg.robot), truth.TruthRobot(cfg.robot)
    rng = np.random.default_rng(3)
    for q in rng.uniform(-100, 100, size=(200, 3)):
        np.testing.assert_allclose(tr.ee_pose(q), kin.forward(q), atol=1e-12)
    for i in range(len(cfg.imaging.planes)):
        np.testing.assert_allclose(truth.image_to_ee(cfg, i), daemon_image_to_ee(cfg, i), atol=1e-12)


def test_elementary_rotations_compose_as_the_beam_frame():
    # theta = 90 deg: the beam straight up (+z), the frame unrotated; phi turns it about z
    e = truth.rot_z(30.0) @ truth.rot_y(90.0 - 90.0)
    np.testing.assert_allclose(e[:3, 2], [0, 0, 1], atol=1e-12)
    b = truth.rot_y(90.0 - 0.0)  # theta = 0: the beam along +x
    np.testing.assert_allclose(b[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(b[:3, 1], [0, 1, 0], atol=1e-12)
