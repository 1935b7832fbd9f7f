"""An absolute plan on the 5-DOF robot in ``niuts sim room``: the room and the daemon as
separate processes, every device on its real transport (J1, the mechanism's rotation, on the
RS-232 SCL drive in degrees; J2-J5 on CiA 402 over slcan; the output on Modbus TCP; the images
on OpenIGTLink), checked from the room's side: its truth log (the focus from its drives'
positions, its output module's state) while the output was on. The spots are poses about the
robot's home at its beam angles (theta 120, phi 0: J1 holds), on the room's static phantom (no
breathing; the breast phantom is tests/integration/test_breast_workflow.py's). The daemon runs on the relaxed limits of a
loaded 2-core machine (tests.helpers.timing, through the end-to-end test's Room)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
import tomli_w

from tests.integration.test_absolute_plan import DURATION_S, TRUTH_TOL_MM, _files, _spots
from tests.integration.test_end_to_end import ROOM_CONFIG, Daemon, Room

pytestmark = pytest.mark.timeout(300)


def _room_config(tmp_path):
    from niuts_daemon.robot import five_dof

    d = tomllib.loads(ROOM_CONFIG.read_text())
    robot = five_dof.robot()
    d["robot"] = robot.model_dump(exclude_none=True)
    d["motion"]["axes"] = [{"joint": j.name, "drive": {"backend": "sim"}} for j in robot.joints]
    d["sim"]["breathing_pp_mm"] = [0.0, 0.0, 0.0]
    path = tmp_path / "room5.toml"
    path.write_text(tomli_w.dumps(d))
    return path


def test_an_absolute_plan_on_the_5dof_robot_over_the_rooms_real_transports(tmp_path):
    spots = _spots("five_dof_parallel")
    foci = [sp.focus_mm for sp in spots]
    plan_file, _ = _files(tmp_path, spots)
    room = Room(tmp_path / "room", config=_room_config(tmp_path))
    daemon = None
    try:
        assert room.info["scl_joint"] == "J1" and sorted(room.info["cia402_nodes"]) == ["J2", "J3", "J4", "J5"]
        daemon = Daemon(room, tmp_path / "daemon.log")
        from niuts_daemon.operator.client import _load_plan

        r = daemon.call("plan", **_load_plan(str(plan_file)))
        assert r["ok"], r
        daemon.ok("track", on=True)
        daemon.fire_absolute_plan(120)
        rec = daemon.ok("plan_record")
    finally:
        if daemon is not None:
            daemon.close()
        room.stop()
    for r, f in zip(rec["spots"], foci, strict=True):
        assert DURATION_S <= r["delivered_s"] <= DURATION_S + 0.2, r
        assert np.linalg.norm(np.asarray(r["focus_mm"]) - f) <= TRUTH_TOL_MM, r
    truth = [x for x in room.truth() if "focus" in x]
    on = [x for x in truth if x["enable"] and x["level"] > 0]
    assert on, "the room's output never came on"
    period = 1.0 / 15.0
    got = np.zeros(len(foci))
    worst = 0.0
    for x in on:
        d = [float(np.linalg.norm(np.asarray(x["focus"]) - np.asarray(f))) for f in foci]
        i = int(np.argmin(d))
        worst = max(worst, d[i])
        assert d[i] <= TRUTH_TOL_MM, (x, foci[i])
        got[i] += period
    assert np.all(got >= DURATION_S - 3 * period) and np.all(got <= DURATION_S + 4 * period), got
    print(f"delivered {[r['delivered_s'] for r in rec['spots']]} s; the room's output on {got.round(3).tolist()} s, "
          f"its focus at most {worst:.3f} mm from the spot")  # fmt: skip
