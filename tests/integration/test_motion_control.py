"""The robot's commands outside tracking through the real control socket, on the simulated
room's devices with the 5-DOF robot (issue 16): home, jog, move, rotate reach their goals (the
room's axes end within the tolerance of the goal), unreachable goals and motions while ARMED
are refused with the reason and move nothing, STOP ends a move with the axes holding, and
`niuts ctl` drives them."""

from __future__ import annotations

import asyncio
import json
import sys
import tomllib

import numpy as np
import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.robot import five_dof, kinematics
from niuts_daemon.robot import motion as M
from tests.helpers.run import run_ctl
from tests.integration.test_control import SIM_ROOM_CONFIG, Client, _with_service

ROBOT = five_dof.robot()
KIN = kinematics.build(ROBOT)


def _cfg(sock, **control):
    """The small machine's room with the 5-DOF robot on its simulated drives, not following.
    On this shared 2-core machine the room's frames and drive reports come late now and then:
    within late_tolerance that only withholds power (none is asked for here) instead of
    latching a fault, which would end the motion under test (the motion's own reaction to a
    fault is tested with STOP here and with faults in tests/unit/niuts_daemon/test_moves.py)."""
    d = tomllib.loads(SIM_ROOM_CONFIG.read_text())
    d["control"] = {"socket": str(sock), **control}
    d["robot"] = ROBOT.model_dump(exclude_none=True)
    d["motion"]["axes"] = [
        {"joint": j.name, "drive": {"backend": "sim"}, "max_status_age_ms": 400.0} for j in ROBOT.joints
    ]
    d["service"].update({"auto_follow": False, "auto_track": False, "late_tolerance": 100, "late_window_s": 1.0})
    return parse_config(d)


async def _motion(c: Client, req: dict, tries: int = 8) -> dict:
    """Start a motion and read its lines to the end: the ``done`` status, or the error reply.
    A fault this machine's load latched (which ends a motion, as it must) is acknowledged and
    the motion asked again."""
    for _ in range(tries):
        await c.call({"id": "ack", "cmd": "acknowledge"})
        r = await c.call(req)
        if not r["ok"]:
            return r  # refused at once
        assert r["result"]["started"] and r["result"]["kind"] == req["cmd"]
        while True:
            r = await c.read(timeout=30.0)
            if r.get("id") != req["id"]:
                continue
            if "done" in r:
                return r
            if "ok" in r:  # the motion ended otherwise
                if any(w in r["error"]["message"] for w in ("fault latched", "not fit to move")):
                    break
                return r
    raise AssertionError(f"{req}: ended by a fault {tries} times")


def _room_q(svc) -> np.ndarray:
    return np.array([a.actual()[0] for a in svc.axes])


async def test_home_jog_move_and_rotate_reach_their_goals(tmp_path):
    sock = tmp_path / "c.sock"

    async def body(svc):
        c = await Client.open(sock)
        goal = (125.0, 5.0, 3.0, 240.0, 10.0)
        r = await _motion(c, {"id": 1, "cmd": "move", "pose": list(goal)})
        assert "done" in r, r
        assert r["done"]["phase"] == "done" and r["done"]["progress"] == 1.0
        q = _room_q(svc)
        assert np.allclose(q, KIN.inverse(goal), atol=M.TOLERANCE)
        assert np.allclose(KIN.pose(q), goal, atol=0.2)
        st = (await c.call({"id": 2, "cmd": "status"}))["result"]["motion"]
        assert st["kind"] == "move" and st["goal"]["theta"] == 125.0 and st["phase"] == "done"
        f0 = KIN.forward(q)[:3, 3]
        r = await _motion(c, {"id": 3, "cmd": "rotate", "angle_deg": -15.0, "speed": 30.0})
        assert "done" in r, r
        q = _room_q(svc)
        assert q[0] == pytest.approx(10.0 - 15.0, abs=M.TOLERANCE)  # J1 turned ...
        assert np.allclose(KIN.forward(q)[:3, 3], f0, atol=0.2)  # ... about the focus, which stayed
        assert r["done"]["elapsed_s"] >= 15.0 / 30.0  # at the lower speed asked
        r = await _motion(c, {"id": 4, "cmd": "jog", "axis": "z", "distance": 6.0})
        assert "done" in r, r
        assert KIN.forward(_room_q(svc))[2, 3] == pytest.approx(f0[2] + 6.0, abs=0.2)
        j2 = _room_q(svc)[1]  # the turn moved it: the mechanism's y follows J1 about the focus
        r = await _motion(c, {"id": 5, "cmd": "jog", "axis": "J2", "distance": -4.0})
        assert "done" in r and _room_q(svc)[1] == pytest.approx(j2 - 4.0, abs=M.TOLERANCE)
        r = await _motion(c, {"id": 6, "cmd": "home"})
        assert "done" in r, r
        assert np.allclose(_room_q(svc), ROBOT.home, atol=M.TOLERANCE)
        assert r["done"]["q"] == pytest.approx(dict(zip(KIN.joint_names, ROBOT.home, strict=True)), abs=M.TOLERANCE)
        c.close()

    await _with_service(_cfg(sock), body)


async def test_refusals_name_the_reason_and_move_nothing(tmp_path):
    sock = tmp_path / "c.sock"

    async def body(svc):
        c = await Client.open(sock)
        before = _room_q(svc)
        r = await c.call({"id": 1, "cmd": "move", "pose": [120.0, 0.0, 150.0, 240.0, 0.0]})
        assert r["error"]["code"] == "refused"
        assert (
            "move: the goal is unreachable: joint J2 = 150.000 outside its range [-100, 100]" in r["error"]["message"]
        )
        r = await c.call({"id": 2, "cmd": "move", "pose": [1.0, 2.0, 3.0]})
        assert r["error"]["code"] == "refused" and "a pose is 5 values (theta, x, y, z, phi)" in r["error"]["message"]
        r = await c.call({"id": 3, "cmd": "jog", "axis": "J1", "distance": 300.0})
        assert (
            r["error"]["code"] == "refused"
            and "joint J1 = 300.000 outside its range [-157, 243]" in r["error"]["message"]
        )
        r = await c.call({"id": 4, "cmd": "jog", "axis": "x", "distance": True})
        assert r["error"]["code"] == "invalid" and "distance" in r["error"]["message"]
        # armed: no motion (acknowledge and arm again after a late frame this machine latched)
        t_end = asyncio.get_running_loop().time() + 60
        while svc.supervisor.mode.value != "ARMED":
            await c.call({"id": "ack", "cmd": "acknowledge"})
            await c.call({"id": "arm", "cmd": "arm"})
            assert asyncio.get_running_loop().time() < t_end, svc.supervisor.faults
        r = await c.call({"id": 5, "cmd": "home"})
        assert r["error"]["code"] == "refused" and "only while DISARMED (now ARMED)" in r["error"]["message"]
        await c.call({"id": 6, "cmd": "stop"})
        r = await c.call({"id": 7, "cmd": "follow", "on": True})
        assert r["ok"]
        r = await c.call({"id": 8, "cmd": "jog", "axis": "y", "distance": 1.0})
        assert r["error"]["code"] == "refused" and "following is on: follow off first" in r["error"]["message"]
        await c.call({"id": 9, "cmd": "follow", "on": False})
        assert np.allclose(_room_q(svc), before, atol=1e-9)  # nothing moved
        c.close()

    await _with_service(_cfg(sock), body)


async def test_stop_ends_a_move_at_once_and_the_axes_hold(tmp_path):
    sock = tmp_path / "c.sock"

    async def body(svc):
        c, other = await Client.open(sock), await Client.open(sock)
        await c.call({"id": "ack", "cmd": "acknowledge"})
        r = await c.call({"id": 1, "cmd": "jog", "axis": "J2", "distance": 30.0, "speed": 5.0})  # 6 s
        assert r["ok"] and r["result"]["started"]
        progress = None
        while progress is None or progress["progress"] < 0.2:
            line = await c.read(timeout=30.0)
            assert "ok" not in line, line  # not ended by a latched fault (late_tolerance)
            progress = line.get("progress", progress)
        # while it runs: arming and following are refused
        r = await other.call({"id": 2, "cmd": "arm"})
        assert r["error"]["code"] == "refused" and "a jog motion is running" in r["error"]["message"]
        r = await other.call({"id": 3, "cmd": "follow", "on": True})
        assert r["error"]["code"] == "refused" and "a jog motion is running" in r["error"]["message"]
        r = await other.call({"id": 4, "cmd": "stop"})
        assert r["ok"]
        while True:
            line = await c.read(timeout=10.0)
            if line.get("id") == 1 and "ok" in line:
                break
        assert line["error"]["code"] == "failed" and "stopped by" in line["error"]["message"]
        await asyncio.sleep(0.3)  # the room applies the last setpoint it had
        held = _room_q(svc)
        await asyncio.sleep(1.0)
        assert np.allclose(_room_q(svc), held, atol=1e-9)  # the axes hold where they are
        assert 0.1 * 30.0 < held[1] < 0.9 * 30.0  # short of the goal
        st = (await other.call({"id": 5, "cmd": "status"}))["result"]["motion"]
        assert st["phase"] == "stopped" and st["q"]["J2"] == pytest.approx(held[1], abs=1.0)
        c.close()
        other.close()

    await _with_service(_cfg(sock), body)


async def test_ctl_moves_the_robot(tmp_path):
    sock = tmp_path / "c.sock"

    async def ctl(*args):
        return await run_ctl(sock, *args)

    async def body(svc):
        rc, _, err = await ctl("move", "120", "0", "150", "240", "0")
        assert rc == 1 and "joint J2 = 150.000 outside its range [-100, 100]" in err and "[refused]" in err
        rc, _, err = await ctl("rotate", "5", "--about", "sideways")
        assert rc == 2 and "invalid choice" in err
        for _ in range(8):  # a fault this machine's load latched ends the motion: acknowledge, ask again
            await ctl("ack")
            rc, out, err = await ctl("--json", "jog", "J1", "-12.5")
            if rc == 0 or "latched" not in err:
                break
        assert rc == 0, err
        done = json.loads(out)
        assert done["phase"] == "done" and done["q"]["J1"] == pytest.approx(-12.5, abs=M.TOLERANCE)
        assert _room_q(svc)[0] == pytest.approx(-12.5, abs=M.TOLERANCE)
        rc, out, _ = await ctl("status")
        assert rc == 0 and 'motion jog {"axis": "J1", "distance": -12.5}: done 100 %' in out

    await _with_service(_cfg(sock), body)


async def test_a_scan_records_its_frames_with_their_poses_for_the_volume(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock).model_copy(
        update={"recording": _cfg(sock).recording.model_copy(update={"directory": str(tmp_path)})}
    )

    async def body(svc):
        c = await Client.open(sock)
        r = await _motion(c, {"id": 1, "cmd": "scan", "axis": "y", "length_mm": 12.0, "speed_mm_s": 8.0})
        assert "done" in r, r
        done = r["done"]
        assert done["kind"] == "scan" and done["elapsed_s"] >= 12.0 / 8.0
        assert svc.session_recorder is None  # the scan's own recording is closed
        c.close()
        return done["recording"]["file"]

    path = await _with_service(cfg, body)
    await asyncio.get_running_loop().shutdown_default_executor()  # the recorder's open and close threads
    from niuts_daemon.volume.session import frames_from_session

    frames = frames_from_session(path, "center")
    ys = np.array([f.transforms[("Image", "Reference")][1, 3] for f in frames])
    assert len(frames) >= 8  # 1.5 s at up to 15 frames/s (fewer on a loaded machine), and the time around it
    assert np.ptp(ys) == pytest.approx(12.0, abs=0.5)  # placed along the scan, start to end
    p = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "niuts_daemon.cli",
        "volume",
        "build",
        "--session",
        str(path),
        "--plane",
        "center",
        "--spacing-mm",
        "1.0",
        "--out",
        str(tmp_path / "scan.nrrd"),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await p.communicate()
    assert p.returncode == 0, err.decode()
    assert (tmp_path / "scan.nrrd").stat().st_size > 0


async def test_a_motion_longer_than_the_idle_timeout_keeps_its_connection(tmp_path):
    """The requester only reads while the robot moves (as a watcher does): the idle timeout
    does not close its connection before the motion's end comes."""
    sock = tmp_path / "c.sock"

    async def body(svc):
        c = await Client.open(sock)
        r = await _motion(c, {"id": 1, "cmd": "jog", "axis": "J2", "distance": 8.0, "speed": 4.0})  # 2 s
        assert "done" in r, r
        assert r["done"]["elapsed_s"] > 1.5
        c.close()

    await _with_service(_cfg(sock, idle_timeout_s=0.5), body)
