"""Kinematics: the 5-DOF parallel-link robot (eq. 1-4) and the XYZ stage; the robot CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon.errors import Unreachable
from niuts_daemon.robot import five_dof, kinematics
from tests.paths import REPO

ROBOT = five_dof.robot()
KIN = five_dof.FiveDofParallel(ROBOT)
LIM = kinematics.JointLimits(ROBOT)

poses = st.tuples(
    st.floats(20, 200), st.floats(-300, 300), st.floats(-120, 120), st.floats(0, 450), st.floats(-180, 260)
)


def _eq1_to_4(theta, x, y, z, phi, d=ROBOT.five_dof):
    """The paper's equations written out once more, literally (with eq. 2's z), as an oracle."""
    r, fac, om = math.hypot(d.fx, d.fy), math.atan2(d.fy, d.fx), math.radians(d.omega_deg)
    th = math.radians(theta)
    ax, az = x - r * math.cos(th - om + fac), z - r * math.sin(th - om + fac)
    cx, cz = ax + d.l1 * math.cos(th - om), az + d.l1 * math.sin(th - om)
    bx = ax + d.l3
    bz = cz - math.sqrt(d.l2**2 - (bx - cx) ** 2)
    return [phi, y, ax, ax - math.sqrt(d.l4**2 - az**2), bx - math.sqrt(d.l5**2 - bz**2)]


@settings(max_examples=3000, deadline=None)
@given(poses)
def test_ik_then_fk_returns_the_pose_and_every_joint_is_in_range(pose):
    try:
        q = KIN.inverse(pose)
    except Unreachable:
        return
    assert np.all(np.isfinite(q))
    assert np.all(q >= LIM.lo) and np.all(q <= LIM.hi)
    back = KIN.pose(q)
    assert abs(back[0] - pose[0]) < 1e-9  # theta (deg)
    assert np.abs(back[1:4] - np.asarray(pose[1:4])).max() < 1e-6  # focus (mm)
    assert abs(back[4] - pose[4]) < 1e-9
    np.testing.assert_allclose(q, _eq1_to_4(*pose), atol=1e-9)


@settings(max_examples=2000, deadline=None)
@given(poses)
def test_unreachable_poses_raise_the_documented_error_never_nan(pose):
    try:
        q = KIN.inverse(pose)
    except Unreachable as exc:
        assert str(exc)  # a reason
        return
    assert np.all(np.isfinite(q))


def test_the_workspace_is_not_empty_and_the_home_pose_is_inside():
    q = np.asarray(ROBOT.home)
    LIM.check(q)
    np.testing.assert_allclose(KIN.pose(q), five_dof.HOME_POSE, atol=1e-9)
    reachable = sum(
        1
        for th in range(40, 181, 20)
        for x in range(-200, 201, 25)
        for z in range(100, 401, 25)
        if _ok((th, x, 0, z, 0))
    )
    assert reachable > 100


def _ok(pose):
    try:
        KIN.inverse(pose)
        return True
    except Unreachable:
        return False


def test_fk_with_the_printed_eq2_would_not_close_the_loop():
    """The typo check: with y in A_z (as printed), fk(ik(pose)) misses z by the y - z offset."""
    theta, x, y, z, phi = 120.0, 0.0, 30.0, 230.0, 0.0
    d = ROBOT.five_dof
    r, fac, om = math.hypot(d.fx, d.fy), math.atan2(d.fy, d.fx), math.radians(d.omega_deg)
    az_printed = y - r * math.sin(math.radians(theta) - om + fac)
    az_right = KIN.pose(KIN.inverse((theta, x, y, z, phi)))[3] - r * math.sin(math.radians(theta) - om + fac)
    assert abs(az_printed - az_right) == pytest.approx(abs(z - y))


@pytest.mark.parametrize(
    "pose, reason",
    [
        ((40.0, 0.0, 0.0, 240.0, 0.0), "J4"),  # a slider past its range
        ((-20.0, 0.0, 0.0, 250.0, 0.0), "cannot reach"),  # the C-B link cannot span
        ((120.0, 0.0, 0.0, 30.0, 0.0), "rail"),  # joint A under the rail
        ((120.0, 0.0, 150.0, 230.0, 0.0), "J2"),  # y beyond J2's +-100 mm
        ((120.0, 0.0, 0.0, 230.0, 250.0), "J1"),  # phi beyond J1's 243 deg
        ((float("nan"), 0.0, 0.0, 230.0, 0.0), "theta"),
        ((120.0, float("inf"), 0.0, 230.0, 0.0), "x"),
    ],
)
def test_named_unreachable_poses(pose, reason):
    with pytest.raises(Unreachable, match=reason):
        KIN.inverse(pose)


def test_poses_near_the_mode_switch_are_refused():
    # A, C, B align where (C - A) x (B - C) = 0: theta = Omega - 60 deg = 30 deg with l1 = l2 = l3
    with pytest.raises(Unreachable, match="singular|assembly mode"):
        KIN.inverse((31.0, 100.0, 0.0, 200.0, 0.0), check_limits=False)


def test_solve_focus_keeps_the_beam_and_works_in_the_base_frame():
    q_ref = KIN.inverse((130.0, 20.0, 10.0, 240.0, 30.0))
    target = KIN.forward(q_ref)[:3, 3] + np.array([3.0, -2.0, 1.5])
    q = KIN.solve_focus(target, q_ref)
    np.testing.assert_allclose(KIN.forward(q)[:3, 3], target, atol=1e-9)
    assert KIN.pose(q)[0] == pytest.approx(130.0) and KIN.pose(q)[4] == pytest.approx(30.0)
    m = KIN.forward(q)
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    beam = m[:3, 2]  # z of the end-effector frame is the beam: theta 130 in the plane turned 30 deg
    t, p = math.radians(130.0), math.radians(30.0)
    np.testing.assert_allclose(beam, [math.cos(t) * math.cos(p), math.cos(t) * math.sin(p), math.sin(t)], atol=1e-12)


def test_fk_of_impossible_joints_raises():
    with pytest.raises(Unreachable, match="joint A"):
        KIN.pose([0, 0, 100.0, -150.0, 0])
    with pytest.raises(Unreachable):
        KIN.pose([0, 0, float("nan"), 0, 0])


def test_xyz_stage_is_the_second_model_chosen_by_name():
    kin = kinematics.build(kinematics.xyz_robot())
    np.testing.assert_allclose(kin.solve_focus(np.array([1.0, 2.0, 3.0]), np.zeros(3)), [1, 2, 3])
    with pytest.raises(Unreachable, match="outside its range"):
        kin.solve_focus(np.array([101.0, 0, 0]), np.zeros(3))


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "robot", *args], capture_output=True, text=True, timeout=60, cwd=REPO
    )


def test_robot_cli_ik_fk_round_trip_in_full_precision_and_exit_2_when_unreachable():
    r = _cli("ik", "130", "20", "10", "240", "30")
    assert r.returncode == 0, r.stderr
    q = json.loads(r.stdout)
    assert list(q) == ["J1", "J2", "J3", "J4", "J5"]
    r = _cli("fk", *(repr(v) for v in q.values()))
    assert r.returncode == 0, r.stderr
    p = json.loads(r.stdout)
    assert list(p) == ["theta", "x", "y", "z", "phi"]
    assert abs(p["x"] - 20) < 1e-9 and abs(p["z"] - 240) < 1e-9 and abs(p["theta"] - 130) < 1e-9
    bad = _cli("ik", "40", "0", "0", "240", "0")
    assert bad.returncode == 2 and "J4" in bad.stderr and bad.stdout == ""
    st_ = _cli("ik", "--model", "xyz_stage", "1", "2", "3")
    assert st_.returncode == 0 and json.loads(st_.stdout) == {"X": 1.0, "Y": 2.0, "Z": 3.0}
    ws = _cli("workspace", "--theta", "90", "--step", "20")
    assert ws.returncode == 0 and json.loads(ws.stdout)["reachable_cells"] > 0
