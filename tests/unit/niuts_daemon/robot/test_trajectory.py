"""The trajectory generator of the robot's motions outside tracking: every joint within its
max_speed and max_accel at every step, from the start to exactly the goal; paths checked
sample by sample before anything moves, with the joint and its limit named."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon.config import load_config
from niuts_daemon.errors import Unreachable
from niuts_daemon.robot import five_dof, kinematics, trajectory
from niuts_daemon.robot import motion as M
from tests.paths import DEFAULT_CONFIG

FIVE = five_dof.robot()
KIN5 = kinematics.build(FIVE)
STAGE = load_config(DEFAULT_CONFIG).robot
KINXYZ = kinematics.build(STAGE)
DT = 0.002  # finer than any cycle: what a drive commanded this often would see


def _limits(robot):
    vmax = np.array([j.max_speed for j in robot.joints], dtype=float)
    return vmax, trajectory.accelerations(vmax, [j.max_accel for j in robot.joints])


def _within_limits(traj, vmax, amax, rel=1e-6):
    v, a = trajectory.joint_speeds(traj, max(DT, traj.duration / 3000))
    assert np.all(np.abs(v) <= vmax * (1 + rel) + 1e-9), (np.abs(v).max(axis=0), vmax)
    # the second difference at DT also sees the jumps of acceleration between phases: within amax all the same
    assert np.all(np.abs(a) <= amax * (1 + rel) + 1e-6), (np.abs(a).max(axis=0), amax)


def _line(q0, q1):
    return lambda s: q0 + s * (q1 - q0)


@settings(max_examples=200, deadline=None)
@given(
    q0=st.lists(st.floats(-100, 100), min_size=3, max_size=3),
    dq=st.lists(st.floats(-150, 150), min_size=3, max_size=3),
    vmax=st.lists(st.floats(0.5, 2000), min_size=3, max_size=3),
    amax=st.lists(st.floats(1.0, 20000), min_size=3, max_size=3),
    speed=st.one_of(st.none(), st.floats(0.01, 100)),
)
def test_a_straight_joint_path_keeps_every_limit_and_ends_exactly_at_the_goal(q0, dq, vmax, amax, speed):
    q0, q1 = np.array(q0), np.array(q0) + np.array(dq)
    vmax, amax = np.array(vmax), np.array(amax)
    path = _line(q0, q1)
    _, qs = trajectory.sample_path(path, 16)
    traj = trajectory.time_scale(path, qs, vmax, amax, speed)
    _within_limits(traj, vmax, amax)
    assert np.array_equal(traj.at(0.0), q0)
    assert np.array_equal(traj.at(traj.duration), traj.goal) and np.allclose(traj.goal, q1)
    assert np.array_equal(traj.at(traj.duration + 5.0), traj.goal)
    s = [traj.s_at(t) for t in np.linspace(0, traj.duration, 200)]
    assert np.all(np.diff(s) >= -1e-12) and s[0] == 0.0 and s[-1] == 1.0  # never backwards
    if speed is not None and np.max(np.abs(q1 - q0)) > 1e-6:  # below that nothing moves: done at once
        assert traj.v_peak <= speed * (1 + 1e-12)


def test_the_slowest_joint_sets_the_pace_and_all_arrive_together():
    vmax, amax = np.array([10.0, 100.0]), np.array([1000.0, 1000.0])
    q0, q1 = np.zeros(2), np.array([20.0, 20.0])
    path = _line(q0, q1)
    traj = trajectory.time_scale(path, trajectory.sample_path(path, 16)[1], vmax, amax)
    v, _ = trajectory.joint_speeds(traj, DT)
    assert np.abs(v[:, 0]).max() == pytest.approx(10.0 / trajectory.MARGIN, rel=1e-3)  # J0 cruises at its limit
    assert np.allclose(v[:, 0], v[:, 1])  # one path: the joints move in step
    assert traj.duration == pytest.approx(20.0 / (10.0 / trajectory.MARGIN) + (10.0 / 1000.0), rel=0.05)


def test_a_joint_without_max_accel_ramps_in_the_default_time():
    a = trajectory.accelerations(np.array([45.2, 10.0]), [None, 100.0])
    assert a[0] == pytest.approx(45.2 / trajectory.DEFAULT_RAMP_S) and a[1] == 100.0


poses = st.tuples(st.floats(115, 135), st.floats(-20, 5), st.floats(-40, 40), st.floats(240, 260), st.floats(-30, 30))


@settings(max_examples=30, deadline=None)
@given(start=poses, goal=poses, speed=st.one_of(st.none(), st.floats(1, 50)))
def test_a_five_dof_move_keeps_every_limit_along_its_curved_joint_path(start, goal, speed):
    vmax, amax = _limits(FIVE)
    q0 = KIN5.inverse(start)
    traj = M.plan(M.move(FIVE, KIN5, q0, list(goal)), vmax, amax, speed)
    _within_limits(traj, vmax, amax, rel=0.02)  # the path's curvature between samples: within MARGIN
    assert np.allclose(KIN5.pose(traj.at(traj.duration)), goal, atol=1e-9)
    assert np.allclose(traj.at(0.0), q0, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(start=poses, angle=st.floats(-60, 60), about=st.sampled_from(["phi", "theta"]))
def test_rotating_the_beam_keeps_the_focus_where_it_is(start, angle, about):
    vmax, amax = _limits(FIVE)
    q0 = KIN5.inverse(start)
    try:
        traj = M.plan(M.rotate(FIVE, KIN5, q0, angle, about), vmax, amax)
    except Unreachable:
        return  # a turn the workspace does not allow is refused before anything moves (tested below)
    f0 = KIN5.forward(q0)[:3, 3]
    for t in np.linspace(0.0, traj.duration, 25):
        assert np.allclose(KIN5.forward(traj.at(t))[:3, 3], f0, atol=1e-6)
    _within_limits(traj, vmax, amax, rel=0.02)


def test_a_focus_jog_goes_straight_along_the_axis():
    vmax, amax = _limits(STAGE)
    q0 = np.asarray(STAGE.home, dtype=float)
    traj = M.plan(M.jog(STAGE, KINXYZ, q0, "y", -12.5), vmax, amax, speed=5.0)
    assert traj.v_peak * 12.5 <= 5.0 + 1e-9  # the asked speed, mm/s of the focus
    assert np.allclose(traj.goal, q0 + [0.0, -12.5, 0.0])
    q5 = KIN5.inverse((120.0, 0.0, 0.0, 240.0, 10.0))
    vmax5, amax5 = _limits(FIVE)
    t5 = M.plan(M.jog(FIVE, KIN5, q5, "x", 8.0), vmax5, amax5)
    f0 = KIN5.forward(q5)[:3, 3]
    for t in np.linspace(0, t5.duration, 20):
        f = KIN5.forward(t5.at(t))[:3, 3]
        assert np.allclose(f[1:], f0[1:], atol=1e-6) and f0[0] - 1e-6 <= f[0] <= f0[0] + 8.0 + 1e-6
        assert np.allclose(KIN5.forward(t5.at(t))[:3, 2], KIN5.forward(q5)[:3, 2], atol=1e-9)  # the beam kept


def test_unreachable_goals_and_paths_are_refused_naming_the_joint_and_its_limit():
    vmax, amax = _limits(FIVE)
    q0 = np.asarray(FIVE.home, dtype=float)
    with pytest.raises(
        Unreachable, match=r"move: the goal is unreachable: joint J2 = 150\.000 outside its range \[-100, 100\]"
    ):
        M.plan(M.move(FIVE, KIN5, q0, [120.0, 0.0, 150.0, 240.0, 0.0]), vmax, amax)
    with pytest.raises(Unreachable, match=r"joint J1 = 250\.000 outside its range \[-157, 243\]"):
        M.plan(M.rotate(FIVE, KIN5, q0, 250.0), vmax, amax)
    with pytest.raises(Unreachable, match=r"a pose is 5 values"):
        M.move(FIVE, KIN5, q0, [0.0, 0.0, 0.0])
    # both ends reachable, the way between them not: the 5-DOF robot's workspace is not convex
    q_start = KIN5.inverse((87.3, 78.0, 0.0, 284.4, 0.0))
    with pytest.raises(Unreachable, match=r"move: unreachable 6\d % of the way: "):
        M.plan(M.move(FIVE, KIN5, q_start, [128.0, 91.9, 0.0, 201.7, 0.0]), vmax, amax)
    sv, sa = _limits(STAGE)
    qs = np.asarray(STAGE.home, dtype=float)
    with pytest.raises(Unreachable, match=r"joint Z = 140\.000 outside its range \[-50, 50\]"):
        M.plan(M.move(STAGE, KINXYZ, qs, [0.0, 0.0, 200.0]), sv, sa)
    with pytest.raises(Unreachable, match="xyz_stage cannot turn the beam"):
        M.rotate(STAGE, KINXYZ, qs, 10.0)
    with pytest.raises(Unreachable, match="jog axis 'J9'"):
        M.jog(STAGE, KINXYZ, qs, "J9", 1.0)


def test_the_motion_steps_to_the_goal_and_is_done_within_the_tolerance():
    vmax, amax = _limits(STAGE)
    q0 = np.asarray(STAGE.home, dtype=float)
    traj = M.plan(M.jog(STAGE, KINXYZ, q0, "X", 3.0), vmax, amax)
    m = M.Motion("jog", {"axis": "X", "distance": 3.0}, traj, KINXYZ.joint_names)
    sp, fault = m.step(100.0, q0)
    assert fault is None and np.allclose(sp, q0) and m.phase == "moving"
    sp, _ = m.step(100.0 + traj.duration / 2, q0)
    assert 0.0 < sp[0] < 3.0 and m.status()["progress"] == pytest.approx(0.5, abs=0.01)
    sp, _ = m.step(100.0 + traj.duration, q0)  # the axes not there yet: settling on the goal
    assert m.phase == "settling" and np.allclose(sp, traj.goal)
    sp, _ = m.step(100.0 + traj.duration + 0.1, traj.goal + 0.01)
    assert m.phase == "done" and m.finished and m.status()["progress"] == 1.0
    assert m.step(200.0, traj.goal) == (None, None)  # nothing more is sent


def test_a_motion_that_never_gets_there_times_out_naming_the_joint():
    vmax, amax = _limits(STAGE)
    q0 = np.asarray(STAGE.home, dtype=float)
    traj = M.plan(M.jog(STAGE, KINXYZ, q0, "y", 2.0), vmax, amax)
    m = M.Motion("jog", {}, traj, KINXYZ.joint_names)
    m.step(0.0, q0)
    sp, fault = m.step(traj.duration + m.settle_s + 0.01, q0)
    assert sp is None and m.phase == "failed"
    assert fault is not None and "jog timed out: joint Y at 0.000, goal 2.000" in fault
