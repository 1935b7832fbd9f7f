"""Calibrate in the simulated room, then treat: the room's true chain is a few mm and degrees off
the typed-in one ([sim.chain_error]); its N-wire session (`niuts sim nwire-scan`) is calibrated
with `niuts calibrate probe | hand-eye | chain`, the daemon arms on that chain file, and the
room's ground truth shows the focus on the target while power is on. The same treatment on the
typed-in chain lands off target by about the chain's error: the calibration is what puts it there.

Ground truth, from the room's side only: the daemon tracks the tissue under each plane's ROI
centre in the first frame after `track on`. The room knows where that pixel really was (its
joints in truth.jsonl and its own true chain), so the tracked target is the point nearest both
planes' true lines through it (the daemon's own stereo rule, with the true geometry), and it
moves with the room's breathing target from there. Tracking is switched on in the breathing's
end-exhale pause, so which frame became the template hardly matters (the tissue then moves
under 1 mm/s). Each daemon gets a room of its own, with the same true chain."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import tomli_w

from niuts_daemon.cli import main
from niuts_daemon.config import load_config
from simroom.truth import TruthRobot, image_to_ee
from tests.helpers.timing import patient_timing
from tests.integration.test_end_to_end import ROOM_CONFIG, Daemon, Room
from tests.paths import REPO

pytestmark = pytest.mark.timeout(300)

LIMIT_MM = 1.5  # the default target is a stone
CHAIN_ERROR = {
    # 2.4 mm at the focus, nearly all in depth, and 2 deg about the beam: errors that keep the focus
    # in both true planes (an offset across a plane would leave its tracked tissue out of the
    # plane once the calibrated robot puts the focus on it; the real system would see that too)
    "probe_to_ee_mm": [0.0, 0.0, 1.5],
    "probe_to_ee_deg": [0.0, 0.0, 2.0],
    "image_to_probe_mm": [0.5, 0.5, 0.0],
    "image_to_probe_deg": [0.0, 0.0, 0.5],
}


class CalibrationRoom(Room):
    """The end-to-end test's room on a configuration of our own."""

    def __init__(self, workdir: Path, config: Path):
        self.dir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "niuts_daemon.cli", "sim", "room", "--dir", str(workdir), "--config", str(config)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.info = json.loads(self.proc.stdout.readline())


def _room_config(tmp_path: Path) -> Path:
    d = tomllib.loads(ROOM_CONFIG.read_text())
    d["sim"]["chain_error"] = CHAIN_ERROR
    # a calmer patient than the end-to-end test's (40 % of its breathing): this test is about the
    # chain; on a loaded machine a latched fault stops the robot, and the target must stay in
    # the tracking window until the operator acknowledges (the full breathing is test_end_to_end's)
    d["sim"]["breathing_pp_mm"] = [6.0, 1.2, 2.4]
    path = tmp_path / "room.toml"
    path.write_text(tomli_w.dumps(d))
    return path


def _calibrate(room_config: Path, out: Path) -> Path:
    """The room's calibration session, calibrated through the command line as an operator would."""
    assert main(["sim", "nwire-scan", "--config", str(room_config), "--out", str(out)]) == 0
    planes = ("center", "lateral")
    for p in planes:
        args = ["--calibration", f"{out}/{p}-calibration.igs.mha", "--validation", f"{out}/{p}-validation.igs.mha"]
        assert (
            main(["calibrate", "probe", *args, "--phantom", f"{out}/phantom-{p}.xml", "--json", f"{out}/{p}.json"]) == 0
        )
    assert main(["calibrate", "hand-eye", "--poses", f"{out}/hand-eye.json", "--json", f"{out}/he.json"]) == 0
    probes = [a for p in planes for a in ("--probe", f"{p}={out}/{p}.json")]
    assert main(["calibrate", "chain", *probes, "--hand-eye", f"{out}/he.json", "--out", f"{out}/chain.json"]) == 0
    return out / "chain.json"


def _in_exhale_pause(room: Room, timeout: float = 15.0) -> None:
    """Wait until the room's target is in the breathing's end-exhale pause (moving under 1 mm/s)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        lines = [x for x in room.truth()[-4:] if x.get("target") is not None]
        if len(lines) == 4:
            speeds = [
                math.dist(a["target"], b["target"]) / (b["t"] - a["t"]) for a, b in zip(lines, lines[1:], strict=False)
            ]
            if max(speeds) < 1.0 and lines[-1]["t"] > time.monotonic() - 0.2:
                return
        time.sleep(0.02)
    raise AssertionError("the room's target never paused")


def _treat(room: Room, config: Path, log: Path) -> tuple[float, float]:
    """One daemon on ``config``: track from the exhale pause, follow, one spot at the target.

    A loaded machine latches faults (late frames, a drive's late reply) that stop the robot
    while the target breathes on, and tracking may lose it for a while: the operator then stops,
    acknowledges and tries again (at most three times). The daemon cuts its template once, from
    the first frame after `track on`, so the tracked tissue stays the same throughout. Returns
    the track-on time and the session's end."""
    d = Daemon(SimpleNamespace(info={**room.info, "config": str(config)}), log)
    try:
        d.recover()
        _in_exhale_pause(room)
        t_track = time.monotonic()
        d.ok("track", on=True)
        for attempt in range(3):
            try:
                for _ in range(10):  # a late frame or a drive's report latched on the way
                    d.recover()
                    if d.call("follow", on=True)["ok"]:
                        break
                    time.sleep(0.5)
                else:
                    raise AssertionError("follow refused ten times")
                d.wait_for(lambda s: all(p["state"] == "tracking" for p in s["planes"]), 20, "not tracking")
                time.sleep(3.0)  # the robot has caught up with the breathing
                spot = {"offset_mm": [0.0, 0.0, 0.0], "level": 0.5, "dwell_s": 3.0}
                d.ok("plan", name="calibrated", spots=[spot])
                d.irradiate(timeout=30)
                t_end = time.monotonic() + 40
                while (s := d.status())["plan"]["done"] < 1:
                    assert time.monotonic() < t_end, f"plan not completed: {json.dumps(s)[:1500]}"
                    if s["mode"] == "DISARMED":  # a fault interrupted it: acknowledge and fire again
                        d.irradiate(timeout=30)
                    time.sleep(0.1)
                break
            except AssertionError:
                if attempt == 2:
                    raise
                d.call("stop")
        d.wait_for(lambda s: not s["power"]["enable"], 5, "power stayed on after the plan")
        d.ok("shutdown")
        d.proc.wait(timeout=30)
        return t_track, time.monotonic()
    finally:
        d.close()


def _tracked_target(cfg, roi_px: list[list[int]], q: list[float]) -> np.ndarray:
    """The point nearest both planes' true lines through their ROI centres (the daemon's stereo rule)."""
    robot = TruthRobot(cfg.robot)
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for i, (p, roi) in enumerate(zip(cfg.imaging.planes, roi_px, strict=True)):
        pose = robot.ee_pose(np.asarray(q)) @ image_to_ee(cfg, i)  # the room's TRUE chain
        x, y, w, h = roi
        px = ((x + (w - 1) / 2) * p.spacing_mm[0], (y + (h - 1) / 2) * p.spacing_mm[1])
        point = (pose @ [px[0], px[1], 0.0, 1.0])[:3]
        n = pose[:3, 2]
        proj = np.eye(3) - np.outer(n, n)  # distance to the line through point along the normal
        a += proj
        b += proj @ point
    return np.linalg.solve(a, b)


def _errors(room: Room, cfg, t_track: float, t_end: float) -> np.ndarray:
    """Focus-to-tracked-target distances (mm) of every frame with power on between the two times."""
    truth = [x for x in room.truth() if x.get("target") is not None and t_track - 1 <= x["t"] <= t_end]
    at = min(truth, key=lambda x: abs(x["t"] - t_track))
    start = _tracked_target(cfg, [p.roi_px for p in cfg.imaging.planes], at["q"])
    shift = start - np.asarray(at["target"])  # tracked tissue minus the room's target, which it moves with
    on = [x for x in truth if x["t"] > t_track and x["enable"] and x["level"] > 0]
    assert len(on) > 20, f"too little irradiation to judge: {len(on)} frames"
    return np.array([math.dist(x["focus"], np.asarray(x["target"]) + shift) for x in on])


def _session(tmp_path: Path, room_config: Path, chain: Path | None) -> tuple[np.ndarray, Path]:
    """A fresh room (the drives a stopped daemon left faulted would hold the next one up) and one
    daemon on the calibrated chain, or on the typed-in one; the errors with power on and the room's dir."""
    kind = "calibrated" if chain is not None else "typed-in"
    room = CalibrationRoom(tmp_path / f"room-{kind}", room_config)
    try:
        d = patient_timing(tomllib.loads(Path(room.info["config"]).read_text()))
        if chain is not None:
            d["calibration"] = d.get("calibration", {}) | {"file": str(chain), "required": True}
        config = tmp_path / f"daemon-{kind}.toml"
        config.write_text(tomli_w.dumps(d))
        t_track, t_end = _treat(room, config, tmp_path / f"daemon-{kind}.log")
        return _errors(room, load_config(room_config), t_track, t_end), room.dir
    finally:
        room.stop()


def test_a_treatment_on_the_rooms_own_calibration_lands_on_target_and_the_typed_in_chain_does_not(tmp_path):
    room_config = _room_config(tmp_path)
    chain = _calibrate(room_config, tmp_path / "calibration")
    on_chain, room_dir = _session(tmp_path, room_config, chain)
    typed_in, _ = _session(tmp_path, room_config, None)
    summary = (
        f"calibrated: max {on_chain.max():.2f} median {np.median(on_chain):.2f} mm over {len(on_chain)} frames; "
        f"typed-in: max {typed_in.max():.2f} median {np.median(typed_in):.2f} mm over {len(typed_in)} frames"
    )
    assert on_chain.max() <= LIMIT_MM, summary  # issue 15's goal: the bound of the true chain
    assert np.median(typed_in) > LIMIT_MM and np.median(typed_in) > np.median(on_chain) + 1.0, summary
    # the treatment record names the chain it used
    records = sorted((room_dir / "records").glob("treatment-*.jsonl"))
    first = [json.loads(x) for x in records[0].read_text().splitlines() if x.strip()]
    cal = [e for e in first if e.get("event") == "calibration"]
    assert cal and cal[0]["file"] == str(chain) and cal[0]["sha256"] and not cal[0]["refusals"], first[:3]
    print(summary)
