"""An absolute plan treated end to end through the real control socket, on the simulated room
(its own process: robot axes, output, images rendered for the robot's pose) with the xyz stage
or the 5-DOF robot (its spots at the home pose's beam angles, the focus moved) and a static
target (no breathing; the room's kidney phantom, not a breast): ``niuts ctl plan`` loads niuts plan make's file format,
arm and fire, the daemon moves to each spot, settles, irradiates, cools; every spot gets its
duration, ``niuts ctl plan-record`` gives the record that ``niuts plan evaluate --delivered``
reads, and the room's own truth (where its focus was while its output was on) is on the spots.

The daemon runs on the relaxed limits of a loaded 2-core machine (tests.helpers.timing); a
fault its load latches pauses the plan, which is acknowledged and fired again (resumed)."""

from __future__ import annotations

import asyncio
import json
import sys
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.live import snapshot_of
from niuts_daemon.planning.plan import Plan, PlanParams, Spot, write_plan
from niuts_daemon.robot import five_dof, kinematics
from simroom.truth import TruthRobot
from tests.helpers.run import run_ctl
from tests.helpers.timing import loaded_machine
from tests.integration.test_control import SIM_ROOM_CONFIG, Client, _with_service

pytestmark = pytest.mark.timeout(240)

# the stage's focus is 60 mm below its end-effector: home's focus is (0, 0, 60), on the target;
# the 5-DOF robot's spots are poses (theta, x, y, z, phi) about its home pose, the focus moved so
OFFSETS = [(0.0, 0.0, 0.0), (0.8, 0.0, 0.0), (0.0, 0.8, 0.0)]
FIVE = five_dof.robot()
DURATION_S, COOLING_S, LEVEL = 1.0, 0.4, 0.5
TRUTH_TOL_MM = 0.3  # the room's focus while its output was on, from the spot


def _cfg(sock, model: str, records):
    d = tomllib.loads(SIM_ROOM_CONFIG.read_text())
    d["control"] = {"socket": str(sock)}
    d["service"]["treatment_records"] = str(records)
    if model == "five_dof_parallel":  # as tests/integration/test_motion_control.py: the room's sim drives
        d["robot"] = FIVE.model_dump(exclude_none=True)
        d["motion"]["axes"] = [{"joint": j.name, "drive": {"backend": "sim"}} for j in FIVE.joints]
    d["sim"]["breathing_pp_mm"] = [0.0, 0.0, 0.0]  # a static target: what an absolute plan is for
    d["service"].update({"auto_follow": False, "auto_track": False, "late_tolerance": 100, "late_window_s": 1.0})
    return parse_config(loaded_machine(d))


def _spots(model: str) -> list[Spot]:
    """The plan's spots, with the joints and focus of the model's own kinematics."""
    if model == "xyz_stage":
        foci = [(dx, dy, 60.0 + dz) for dx, dy, dz in OFFSETS]
        return [
            Spot(0, f, (90.0, *f, 0.0), (f[0], f[1], f[2] - 60.0), (0.0, 0.0, 1.0), LEVEL, DURATION_S, COOLING_S)
            for f in foci
        ]
    kin = kinematics.build(FIVE)
    th, x, y, z, ph = five_dof.HOME_POSE
    out = []
    for dx, dy, dz in OFFSETS:
        pose = (th, x + dx, y + dy, z + dz, ph)
        q = kin.inverse(pose)
        f = tuple(float(v) for v in kin.forward(q)[:3, 3])
        out.append(Spot(0, f, pose, tuple(float(v) for v in q), (0.0, 0.0, 1.0), LEVEL, DURATION_S, COOLING_S))
    return out


def _files(tmp_path, spots: list[Spot]):
    plan = tmp_path / "plan.toml"
    z = spots[0].focus_mm[2]
    write_plan(plan, Plan("itest", PlanParams(level=LEVEL, duration_s=DURATION_S, cooling_s=COOLING_S), (z,), spots))
    a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    cx, cy = np.mean([sp.focus_mm[:2] for sp in spots], axis=0)
    contour = [[cx + 2.5 * np.cos(t), cy + 2.5 * np.sin(t), z] for t in a]
    seg = tmp_path / "seg.json"
    seg.write_text(
        json.dumps(
            {
                "format": "niuts-segmentation",
                "version": 1,
                "frame": "base",
                "slices": [{"index": 0, "z_mm": z, "contour_mm": contour}],
            }
        )
    )
    return plan, seg


async def _truth(link, out: list, stop: asyncio.Event) -> None:
    """The room's own status per frame: its axes' positions and its output."""
    last = None
    while not stop.is_set():
        st = link.status
        if st and st.get("t") != last:
            last = st["t"]
            out.append((st["t"], [v[0] for v in st["axes"].values()], list(st["power"])))
        await asyncio.sleep(0.005)


@pytest.mark.parametrize("model", ["xyz_stage", "five_dof_parallel"])
async def test_an_absolute_plan_is_treated_spot_by_spot_on_the_simulated_room(tmp_path, model):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock, model, tmp_path / "records")
    spots = _spots(model)
    foci = [sp.focus_mm for sp in spots]
    plan_file, seg_file = _files(tmp_path, spots)

    async def body(svc):
        link = await svc.ctx.room()
        truth: list = []
        stop = asyncio.Event()
        sampler = asyncio.create_task(_truth(link, truth, stop))
        try:
            c = await Client.open(sock)
            far = replace(spots[1], focus_mm=(150.0, 0.0, 60.0), pose=(120.0, 150.0, 0.0, 230.0, 0.0))
            bad = tmp_path / "bad.toml"
            write_plan(bad, Plan("bad", PlanParams(), (60.0,), [spots[0], far, spots[2]]))
            rc, out, err = await run_ctl(sock, "plan", str(bad))  # refused, naming the spot and why
            assert (
                rc == 1
                and "[refused]" in err
                and f"spot 1 (focus (150.00, 0.00, 60.00) mm) is unreachable for {model}: " in err
            ), err
            assert (await c.call({"id": 0, "cmd": "status"}))["result"]["plan"] is None  # nothing loaded
            gone = tmp_path / "gone.toml"  # a plan whose planning scan is not there: refused, naming it
            write_plan(gone, Plan("gone", PlanParams(), (60.0,), list(spots), volume=str(tmp_path / "scan.nrrd")))
            rc, out, err = await run_ctl(sock, "plan", str(gone))
            assert rc == 1 and "[refused]" in err and "planning scan" in err and "scan.nrrd" in err, err
            assert (await c.call({"id": 0, "cmd": "status"}))["result"]["plan"] is None
            rc, out, err = await run_ctl(sock, "plan", str(plan_file))
            assert rc == 0, err
            st = (await c.call({"id": 1, "cmd": "status"}))["result"]["plan"]
            assert st["kind"] == "absolute" and st["spots"] == 3 and st["spot"] == 0
            meta, _ = snapshot_of(svc, svc.cycle.latest)  # the live views (3D Slicer) see the spots where they are
            assert meta["plan"] == {"name": "itest", "spot": 0, "spots": 3}
            assert [meta["transforms"][f"Spot{k + 1}ToReference"][i][3] for k in range(3) for i in range(3)] == (
                pytest.approx([v for f in foci for v in f])
            )
            assert (await c.call({"id": 2, "cmd": "track", "on": True}))["ok"]
            loop = asyncio.get_running_loop()
            t_end = loop.time() + 90
            stopped = False
            while True:  # fire (again after a STOP, or a fault this machine's load latched: the plan resumes)
                s = (await c.call({"id": "s", "cmd": "status"}))["result"]
                assert loop.time() < t_end, json.dumps(
                    {k: s[k] for k in ("mode", "faults", "plan", "planes", "verdict", "servo_error_mm")}
                )
                if s["plan"]["phase"] == "done" and s["mode"] == "DISARMED":  # the cycle's end disarms
                    break
                if not stopped and s["plan"]["spot"] == 1 and s["plan"]["delivered_s"] >= 0.3:
                    stopped = True  # STOP in the middle of a spot: the plan pauses, fire resumes it
                    assert (await c.call({"id": "stop", "cmd": "stop"}))["ok"]
                    s = (await c.call({"id": "s", "cmd": "status"}))["result"]
                    assert s["mode"] == "DISARMED" and not s["plan"]["running"]
                    await asyncio.sleep(0.5)
                    continue
                if s["mode"] == "DISARMED" and s["plan"]["phase"] != "done":
                    await c.call({"id": "ack", "cmd": "acknowledge"})
                    if all(p["state"] == "tracking" for p in s["planes"]):
                        await c.call({"id": "arm", "cmd": "arm"})
                        await c.call({"id": "fire", "cmd": "fire"})
                await asyncio.sleep(0.2)
            assert s["mode"] == "DISARMED" and s["plan"]["done"] == 3 and stopped
            rc, out, err = await run_ctl(sock, "--json", "status")
            assert rc == 0 and json.loads(out)["plan"]["phase"] == "done"
            rc, out, err = await run_ctl(sock, "status")
            assert "plan 'itest' (absolute): spot 3/3 done" in out, out
            record = tmp_path / "delivered.json"
            rc, out, err = await run_ctl(sock, "plan-record", "--out", str(record))
            assert rc == 0, err
            c.close()
        finally:
            stop.set()
            await sampler
        return truth, json.loads(record.read_text())

    truth, rec = await _with_service(cfg, body)
    # the daemon's record: every spot its duration (within an interval), where it was planned
    for r, f in zip(rec["spots"], foci, strict=True):
        assert DURATION_S <= r["delivered_s"] <= DURATION_S + 0.15, r
        assert np.linalg.norm(np.asarray(r["focus_mm"]) - f) <= TRUTH_TOL_MM, r
    # evaluate reads it, and the treatment record's plan_complete line: every spot delivered
    (treatment,) = (tmp_path / "records").glob("treatment-*.jsonl")
    done = [x for x in map(json.loads, treatment.read_text().splitlines()) if x["event"] == "plan_complete"]
    assert done[0]["delivered"]["spots"] == rec["spots"]
    for delivered in (tmp_path / "delivered.json", treatment):
        p = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "niuts_daemon.cli", "plan", "evaluate", "--segmentation", str(seg_file),
            "--plan", str(plan_file), "--delivered", str(delivered),
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        out, err = await p.communicate()
        assert p.returncode == 0, err.decode()
        assert json.loads(out)["total"]["spots_delivered"] == 3
    # the room's truth: while its output was on, its focus was on a spot, and each spot got its time
    robot = TruthRobot(cfg.robot)
    on = [(t, robot.focus(q)) for t, q, (level, enable) in truth if enable and level > 0]
    assert on, "the room's output never came on"
    period = cfg.service.frame_period_s
    got = np.zeros(len(foci))
    for _, f in on:
        d = [float(np.linalg.norm(f - np.asarray(s))) for s in foci]
        i = int(np.argmin(d))
        assert d[i] <= TRUTH_TOL_MM, (f, foci[i])
        got[i] += period
    assert np.all(got >= DURATION_S - 3 * period) and np.all(got <= DURATION_S + 3 * period), got  # none twice
    worst = max(min(float(np.linalg.norm(f - np.asarray(s))) for s in foci) for _, f in on)
    print(
        f"delivered {[r['delivered_s'] for r in rec['spots']]} s; the room's output on {got.round(3).tolist()} s "
        f"at its frames, its focus at most {worst:.3f} mm from the spot"
    )
