"""The robot's motions outside tracking over a real cycle on in-memory fakes: the mode rules,
the motion stepped through the cycle's setpoints to its goal, and STOP, faults and timeouts
ending it with the axes holding."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from niuts_daemon.moves import MotionFailed
from niuts_daemon.operations import Refused
from niuts_daemon.robot import motion as M
from tests.unit.niuts_daemon.cycle_rig import Rig, operations_on


@pytest.fixture
async def ops():
    async with Rig() as rig:
        o = operations_on(rig)
        await rig.step()  # the drives' positions are known from the first cycle on
        yield o


async def _run(ops, m, limit_s: float = 10.0) -> None:
    """Cycles (every 20 ms) until the motion ends."""
    t_end = time.monotonic() + limit_s
    while not m.finished:
        assert time.monotonic() < t_end, m.status()
        await ops.rig.step()
        await asyncio.sleep(0.02)


def _q(ops) -> np.ndarray:
    return np.array([a.actual()[0] for a in ops.rig.axes])


async def test_a_jog_is_stepped_by_the_cycle_to_its_goal(ops):
    rig = ops.rig
    m = await ops.moves.start("jog", axis="X", distance=3.0)
    assert m.phase == "pending" and ops.status()["motion"]["kind"] == "jog"
    await _run(ops, m)
    assert m.phase == "done"
    assert np.allclose(_q(ops), [3.0, 0.0, 0.0], atol=M.TOLERANCE)
    sent = rig.axes[0].commands
    assert len(sent) > 3 and np.all(np.diff(sent) >= -1e-12) and max(sent) <= 3.0 + 1e-9  # never past the goal
    assert rig.axes[1].commands and np.allclose(rig.axes[1].commands, 0.0)  # every axis gets its cyclic setpoint
    st = await ops.moves.wait(m)
    assert st["phase"] == "done" and st["q"]["X"] == pytest.approx(3.0, abs=M.TOLERANCE)


async def test_move_and_home_reach_their_goals(ops):
    m = await ops.moves.start("move", pose=[2.0, -1.0, 61.5])  # the focus, 60 mm below the end-effector
    await _run(ops, m)
    assert m.phase == "done" and np.allclose(_q(ops), [2.0, -1.0, 1.5], atol=M.TOLERANCE)
    m = await ops.moves.start("home", speed=20.0)
    travel = np.max(np.abs(m.traj.goal - m.traj.start))  # the fastest joint's, about 2 mm
    assert m.traj.v_peak * travel == pytest.approx(20.0)  # the asked speed caps the fastest joint
    await _run(ops, m)
    assert m.phase == "done" and np.allclose(_q(ops), ops.rig.cfg.robot.home, atol=M.TOLERANCE)


async def test_motions_are_refused_unless_disarmed_and_not_following(ops):
    await ops.arm("op")
    with pytest.raises(Refused, match=r"only while DISARMED \(now ARMED\): stop first"):
        await ops.moves.start("jog", axis="X", distance=1.0)
    ops.stop("op")
    ops.controls.following = True
    with pytest.raises(Refused, match="following is on: follow off first"):
        await ops.moves.start("home")
    ops.controls.following = False
    with pytest.raises(Refused, match=r"joint Z = 100\.000 outside its range \[-50, 50\]"):
        await ops.moves.start("jog", axis="Z", distance=100.0)
    with pytest.raises(Refused, match="xyz_stage cannot turn the beam"):
        await ops.moves.start("rotate", angle_deg=5.0)
    assert ops.controls.motion is None and not any(a.commands for a in ops.rig.axes)  # nothing moved


async def test_while_it_runs_arm_fire_follow_and_another_motion_are_refused(ops):
    m = await ops.moves.start("jog", axis="Y", distance=20.0)
    await ops.rig.step()
    for attempt in (ops.arm("op"), ops.fire("op"), ops.follow(True), ops.moves.start("home")):
        with pytest.raises(Refused, match="a jog motion is running"):
            await attempt
    assert not ops.controls.following and ops.supervisor.mode.value == "DISARMED"
    with pytest.raises(Refused, match="a jog motion is running .*the clip needs the probe still"):
        await ops.template(2.0, None, lambda st: asyncio.sleep(0))
    ops.stop("op")
    assert m.phase == "stopped"


async def test_no_motion_while_the_pre_operative_clip_is_recorded(ops):
    ops.template_job = object()  # as while `template` runs
    with pytest.raises(Refused, match="a template acquisition is running"):
        await ops.moves.start("home")


async def test_stop_ends_the_motion_at_once_and_the_axes_hold(ops):
    rig = ops.rig
    m = await ops.moves.start("jog", axis="Y", distance=30.0)
    waiter = asyncio.create_task(ops.moves.wait(m))
    for _ in range(5):
        await rig.step()
        await asyncio.sleep(0.03)
    assert m.phase == "moving"
    ops.stop("op")
    assert m.phase == "stopped" and "stopped by op" in m.why
    held = _q(ops)
    n = len(rig.axes[1].commands)
    for _ in range(3):
        await rig.step()
    assert len(rig.axes[1].commands) == n and np.array_equal(_q(ops), held)  # nothing more sent
    assert 0.0 < held[1] < 30.0
    with pytest.raises(MotionFailed, match="stopped by op; the joints hold at"):
        await waiter


async def test_a_latched_fault_ends_the_motion(ops):
    rig = ops.rig
    m = await ops.moves.start("jog", axis="X", distance=30.0)
    await rig.step()
    rig.supervisor.fault("drive_fault", "axis:Z: following error")
    n = len(rig.axes[0].commands)
    await rig.step()
    assert m.phase == "failed" and "fault latched: drive_fault" in m.why
    assert len(rig.axes[0].commands) == n


async def test_a_motion_that_does_not_arrive_times_out_as_a_fault(ops, monkeypatch):
    monkeypatch.setattr(M, "SETTLE_S", 0.1)
    ops.rig.axes[2].speed = 0.0  # a stuck drive: takes setpoints, never moves
    m = await ops.moves.start("jog", axis="Z", distance=2.0)
    await _run(ops, m)
    assert m.phase == "failed"
    assert "jog timed out: joint Z at 0.000, goal 2.000" in ops.supervisor.faults["motion_timeout"]


async def test_a_motion_no_cycle_steps_fails_as_a_timeout(ops, monkeypatch):
    import niuts_daemon.moves as moves

    monkeypatch.setattr(M, "SETTLE_S", 0.05)
    monkeypatch.setattr(moves, "STALL_S", 0.2)
    m = await ops.moves.start("jog", axis="X", distance=1.0)  # and no frame comes: no cycle
    with pytest.raises(
        MotionFailed, match=r"jog timed out: not done .* after the start \(pending\); nothing had moved"
    ):
        await ops.moves.wait(m)
    assert "motion_timeout" in ops.supervisor.faults and not ops.rig.axes[0].commands
