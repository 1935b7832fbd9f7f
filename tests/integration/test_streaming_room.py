"""3D Slicer's view of a treatment in the simulated room: the room and the daemon as separate
processes on their real transports, the daemon's OpenIGTLink server on, a pyigtl client
connected while the robot follows the breathing target; what it receives is checked against
the room's own ground truth (truth.jsonl: where the target really was, at what time)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest
import tomli_w

from tests.integration.test_end_to_end import Daemon, Room
from tests.paths import REPO

pytestmark = pytest.mark.timeout(300)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_pyigtl_client_during_a_treatment_gets_poses_that_match_the_rooms_ground_truth(tmp_path):
    room = Room(tmp_path / "room")
    d = None
    port = _free_port()
    try:
        cfg_path = tmp_path / "room" / "daemon.toml"
        cfg = tomllib.loads(cfg_path.read_text())
        cfg["streaming"] = {"enabled": True, "host": "127.0.0.1", "port": port}
        cfg_path.write_text(tomli_w.dumps(cfg))
        d = Daemon(room, tmp_path / "daemon.log")
        d.ok("track", on=True)
        for _ in range(10):  # a loaded machine latches a late frame or a drive's report on the way
            d.recover()
            if d.call("follow", on=True)["ok"]:
                break
            time.sleep(0.5)
        d.wait_for(lambda s: all(p["state"] == "tracking" for p in s["planes"]), 30, "not tracking")
        time.sleep(3.0)  # the robot has caught up with the breathing
        out = tmp_path / "igtl.jsonl"
        subprocess.run(
            [sys.executable, "-m", "tests.helpers.igtl_client", str(port), "6", str(out)],
            cwd=REPO,
            check=True,
            timeout=90,
        )
    finally:
        if d is not None:
            d.close()
        room.stop()
    truth = [x for x in room.truth() if x.get("target") is not None]
    assert truth, f"the room wrote no ground truth to {room.info['truth']}"
    tt = np.array([x["t"] for x in truth])
    tp = np.array([x["target"] for x in truth])

    def truth_at(t: float) -> np.ndarray:
        return np.array([np.interp(t, tt, tp[:, k]) for k in range(3)])

    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert "first_image" in lines[0], lines[0]
    snaps, cur = [], {}
    for rec in lines[1:]:
        cur[rec["device"]] = rec
        if rec["device"] == "Status":
            snaps.append(cur | {"status": json.loads(rec["string"])})
            cur = {}
    assert len(snaps) > 10, len(snaps)
    # The room's truth is the stone it put at the focus; the daemon tracks the tissue under its
    # ROI in the first frame it tracked, which was then at the focus with the robot still at home
    # (as test_end_to_end defines it). That tissue is the stone shifted by (focus - stone) at
    # that moment: a constant, since the phantom moves rigidly.
    tracked, truth_p = [], []
    for sn in snaps:
        t_cap = sn["status"]["t_capture"]
        assert tt[0] <= t_cap <= tt[-1]
        if "TargetToReference" in sn:
            tracked.append(np.asarray(sn["TargetToReference"]["matrix"])[:3, 3])
            truth_p.append(truth_at(t_cap))
    tracked, truth_p = np.asarray(tracked), np.asarray(truth_p)
    shift = np.median(tracked - truth_p, axis=0)
    home = np.asarray(truth[0]["focus"])
    at_home = [
        np.asarray(x["focus"]) - np.asarray(x["target"]) for x in truth if np.allclose(x["focus"], home, atol=1e-3)
    ]
    # the shift is the stone's offset from the focus at some moment before the robot moved
    assert at_home and min(float(np.linalg.norm(shift - o)) for o in at_home) < 0.5, (shift, len(at_home))
    target_err = np.linalg.norm(tracked - (truth_p + shift), axis=1)
    placed_err = []
    for sn in snaps:
        tissue = truth_at(sn["status"]["t_capture"]) + shift
        for plane, match in sn["status"]["match_px"].items():
            if match is None:
                continue
            m = np.asarray(sn[f"Image_{plane}"]["matrix"])
            dv = (m @ [match[0], match[1], 0.0, 1.0])[:3] - tissue
            n = m[:3, 2] / np.linalg.norm(m[:3, 2])
            placed_err.append(np.linalg.norm(dv - n * (dv @ n)))
    placed_err = np.asarray(placed_err)
    print(
        f"{len(snaps)} snapshots; tracked tissue {np.round(shift, 2).tolist()} mm from the room's stone; "
        f"TargetToReference vs truth: median {np.median(target_err):.3f} mm, "
        f"p90 {np.percentile(target_err, 90):.3f} mm; image placement of the tracked target: "
        f"median {np.median(placed_err):.3f} mm, p90 {np.percentile(placed_err, 90):.3f} mm"
    )
    assert len(target_err) >= 10 and len(placed_err) >= 20
    # issue 17: within 0.5 mm of the room's ground truth
    assert np.median(target_err) < 0.5 and np.median(placed_err) < 0.5
    assert np.percentile(target_err, 90) < 1.0 and np.percentile(placed_err, 90) < 1.0
