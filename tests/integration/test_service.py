"""The service end to end on the simulated room (a separate process behind a Unix socket)."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

from niuts_daemon.config import load_config, parse_config
from niuts_daemon.service import Service
from niuts_daemon.tracking import plain
from tests.helpers.run import run_service
from tests.helpers.timing import loaded_machine
from tests.paths import DEFAULT_CONFIG


@pytest.fixture
def cfg():
    return load_config(DEFAULT_CONFIG)


async def test_tracks_follows_and_keeps_power_off_while_disarmed(cfg):
    outs = []
    svc = Service(cfg, on_outcome=outs.append)
    rc = await run_service(svc, 4.0)
    assert rc == 0
    assert len(outs) >= 90, "about 30 cycles per second"
    tracked = [o for o in outs if all(p.trusted for p in o.planes)]
    assert len(tracked) > 0.9 * len(outs)
    true_err = np.array([o.true_error_mm for o in outs[30:]])
    assert np.median(true_err) < 1.5, "the servo follows the breathing target"
    assert max(o.true_error_mm for o in outs) < 5.0
    assert all(o.verdict.level == 0.0 and not o.verdict.enable for o in outs)
    assert all("not_irradiating" in o.verdict.reasons for o in outs)
    assert svc.power.output == (0.0, False)


async def test_power_goes_on_only_with_every_condition_met():
    cfg = parse_config(loaded_machine(tomllib.loads(DEFAULT_CONFIG.read_text())))
    outs = []
    svc = Service(cfg, on_outcome=outs.append)

    async def arm_and_fire(s: Service):
        await asyncio.sleep(0.5)
        await s.power.activate()
        t_end = time.monotonic() + 6.0
        while not s.power.output[1] and time.monotonic() < t_end:
            if s.supervisor.faults:  # a warm-up deadline miss or a late frame may have latched
                s.supervisor.acknowledge()  # (only then: in IRRADIATING it would disarm the fire on its way)
            if s.supervisor.mode.value == "DISARMED":
                s.supervisor.arm(time.monotonic())
            if s.supervisor.mode.value == "ARMED":
                s.supervisor.fire(time.monotonic())
            await asyncio.sleep(0.05)

    rc = await run_service(svc, 8.0, arm_and_fire)
    assert rc == 0
    on = [o for o in outs if o.verdict.enable]
    assert on, "power was allowed on at some point"
    for o in on:
        assert all(p.trusted for p in o.planes)
        assert o.estimate.error_norm <= cfg.target.limit_mm
        assert 0 < o.verdict.level <= cfg.hifu.planned_level  # the power law may scale it down
    assert svc.power.output == (0.0, False), "shutdown turned power off"


async def test_room_death_is_a_fault_not_a_crash(cfg):
    svc = Service(cfg)

    async def kill_room(s: Service):
        await asyncio.sleep(0.3)
        room = await s.ctx.room()
        room._proc.kill()
        await asyncio.sleep(0.5)
        assert "frame_source_lost" in s.supervisor.faults or "stale_frames" in s.supervisor.faults

    assert await run_service(svc, 2.0, kill_room) == 0


async def test_a_frozen_room_is_stale_frames_within_two_periods(cfg):
    svc = Service(cfg)
    seen = {}

    async def freeze(s: Service):
        await asyncio.sleep(0.3)
        room = await s.ctx.room()
        s.supervisor.faults.clear()
        os.kill(room._proc.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            while "stale_frames" not in s.supervisor.faults and time.monotonic() - t0 < 2.0:
                await asyncio.sleep(0.001)
            seen["fault_at"] = time.monotonic()
            seen["last_frame_at"] = s.cycle.latest.t_start
        finally:
            os.kill(room._proc.pid, signal.SIGCONT)

    assert await run_service(svc, 2.0, freeze) == 0
    limit = cfg.service.stale_frame_periods * cfg.service.frame_period_s
    # the stall limit is stale_frame_periods frame periods, from the last frames the daemon saw ...
    # (or a frame captured before the freeze arrived that late: a loaded machine delivers one)
    why = svc.supervisor.faults["stale_frames"]
    late = re.fullmatch(r"frame (\d+) ms old on arrival", why)
    assert why == f"no frame within {limit * 1e3:.0f} ms" or (late and int(late[1]) > limit * 1e3), why
    # ... and it trips within scheduling slack of it after the last frame the daemon saw (the
    # precise fault-to-power-off timing is measured by a benchmark, not asserted here)
    latency = seen["fault_at"] - seen["last_frame_at"]
    assert (late or limit * 0.9 < latency) and latency < limit + 0.5, latency


async def test_unhandled_exception_powers_off_and_exits_nonzero(cfg, monkeypatch):
    calls = {"n": 0}
    real = plain.step

    def exploding(*a, **k):
        calls["n"] += 1
        if calls["n"] > 20:
            raise RuntimeError("boom")
        return real(*a, **k)

    monkeypatch.setattr(plain, "step", exploding)
    svc = Service(cfg)
    rc = await run_service(svc, 5.0)
    assert rc == 1
    assert svc.power.output == (0.0, False)


def _niuts(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "niuts_daemon.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_cli_run_duration_logs_cycles_and_exits_zero():
    p = _niuts("run", "--duration", "3")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err[-2000:]
    lines = [json.loads(x) for x in err.splitlines() if x.startswith("{")]
    summaries = [x for x in lines if x.get("event") == "summary"]
    assert len(summaries) >= 2
    last = summaries[-1]
    for key in ("center_state", "lateral_state", "servo_error_mm", "cycle_p99_ms", "frames", "power"):
        assert key in last, key
    assert any(x["center_state"] == "tracking" for x in summaries), (
        summaries
    )  # (a loaded machine may lose it at the end)
    assert any(x.get("event") == "stopped" and x.get("rc") == 0 for x in lines)


def test_sigterm_powers_off_and_exits_zero():
    p = _niuts("run")
    deadline = time.monotonic() + 60
    for line in p.stderr:  # wait until it is cycling
        if '"summary"' in line or time.monotonic() > deadline:
            break
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err[-2000:]
    events = [json.loads(x).get("event") for x in err.splitlines() if x.startswith("{")]
    assert "signal" in events and events[-1] == "stopped"
    # power off comes before motion stops and devices close
    i_sig = events.index("signal")
    states = [json.loads(x) for x in err.splitlines() if x.startswith("{")][i_sig:]
    closes = [s for s in states if s.get("event") == "device_state" and s.get("new") == "closed"]
    assert closes and closes[0]["device"] == "power:sim"


def test_bad_config_refuses_to_run(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace("cycle_budget_ms = 10.0", "cycle_budget_ms = -1"))
    p = _niuts("run", "--config", str(bad), "--duration", "1")
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2
    assert "service.cycle_budget_ms" in err and str(bad) in err


def _cfg_dict():
    import tomllib

    return tomllib.loads(DEFAULT_CONFIG.read_text())


async def test_one_probe_breast_configuration_tracks_and_follows():
    from niuts_daemon.config import parse_config

    d = _cfg_dict()
    d["imaging"]["planes"] = d["imaging"]["planes"][:1]
    d["sim"]["breathing_pp_mm"] = [10.0, 0.0, 4.0]  # in the one plane: nothing to see out of it
    outs = []
    rc = await run_service(Service(parse_config(d), on_outcome=outs.append), 3.0)
    assert rc == 0 and len(outs) > 60
    assert all(len(o.planes) == 1 for o in outs)
    assert np.mean([o.planes[0].trusted for o in outs]) > 0.9
    assert np.median([o.true_error_mm for o in outs[30:]]) < 1.0


async def test_a_corrupt_frame_in_a_replay_is_a_named_fault_not_a_crash(tmp_path):
    import cv2

    from niuts_daemon.config import parse_config

    rng = np.random.default_rng(7)
    base = cv2.GaussianBlur(rng.normal(size=(300, 400)).astype(np.float32), (0, 0), 2)
    base = ((base - base.min()) / np.ptp(base) * 200 + 20).astype(np.uint8)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(40):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.roll(base, i // 4, axis=1))
    (folder / "020.png").write_bytes(b"\x89PNG truncated")
    d = _cfg_dict()
    d["imaging"]["planes"] = d["imaging"]["planes"][:1]
    d["imaging"]["planes"][0]["source"] = {"backend": "replay", "path": str(folder), "fps": 30.0}
    svc = Service(parse_config(d))
    rc = await run_service(svc, 2.0)
    assert rc == 0
    assert "frame_error" in svc.supervisor.faults
    assert "020.png" in svc.supervisor.faults["frame_error"] and "frame 20" in svc.supervisor.faults["frame_error"]
    assert "stale_frames" in svc.supervisor.faults  # after the error the stream is over: stale, power off
    assert svc.power.output == (0.0, False)


async def test_robust_tracking_from_template_files(tmp_path):
    """Templates built offline from a simulated pre-operative recording drive the daemon."""
    from niuts_daemon.config import parse_config
    from niuts_daemon.recordings import read_all
    from niuts_daemon.tracking import offline
    from niuts_daemon.tracking import template as tm

    d = _cfg_dict()
    # breathing mostly in depth, which both planes see in-plane; the pre-operative video is taken
    # with the probes still (paper step 1), so the breathing shows in the images
    d["sim"]["breathing_pp_mm"] = [3.0, 1.0, 10.0]
    text = DEFAULT_CONFIG.read_text().replace(
        "breathing_pp_mm = [15.0, 3.0, 6.0]", "breathing_pp_mm = [3.0, 1.0, 10.0]"
    )
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text(text)
    rec = tmp_path / "preop"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "niuts_daemon.cli",
            "sim",
            "record",
            "--seconds",
            "18",
            "--fps",
            "15",
            "--config",
            str(cfg_file),
            "--out",
            str(rec),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    for p in d["imaging"]["planes"]:
        t = offline.build_template(*read_all(rec / f"{p['name']}.mkv"), tuple(p["roi_px"]), "robust")
        tm.save(t, tmp_path / f"{p['name']}.npz")
        p["template_file"] = str(tmp_path / f"{p['name']}.npz")
    d["tracking"]["method"] = "robust"
    outs = []
    rc = await run_service(Service(parse_config(d), on_outcome=outs.append), 4.0)
    assert rc == 0
    tracked = [o for o in outs if all(p.trusted for p in o.planes)]
    assert len(tracked) > 0.8 * len(outs)
    assert np.median([o.true_error_mm for o in outs[30:]]) < 1.0


def test_robust_method_requires_template_files():
    from niuts_daemon.config import parse_config
    from niuts_daemon.errors import ConfigError

    d = _cfg_dict()
    d["tracking"]["method"] = "robust"
    with pytest.raises(ConfigError, match="template_file for planes \\['center', 'lateral'\\]"):
        parse_config(d)
