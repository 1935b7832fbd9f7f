"""Status from the device, not from memory: the HIFU power as the output module last read it
back, with its age, and ``unknown`` once the link is down (a pulled cable): in ``ctl status``
and ``watch``, in the session recording and in the report."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time
import tomllib

import numpy as np
import pytest

from drivers.power.modbus import ModbusPowerOutput
from niuts_daemon.config import ModbusPowerBackend, parse_config
from niuts_daemon.errors import DeviceError
from niuts_daemon.operator.client import render_status
from niuts_daemon.operator.readback import STALE_S, power_row, power_status
from niuts_daemon.records.session import read_session
from niuts_daemon.service import Service
from simroom.devices.modbus_module import OutputModule, SimModbusModule
from tests.helpers.run import run_service
from tests.paths import DEFAULT_CONFIG, REPO


@pytest.fixture
async def module():
    sim = await SimModbusModule(OutputModule()).start()
    yield sim
    await sim.stop()


async def test_the_status_is_what_the_module_read_back_and_unknown_once_it_is_silent(module):
    out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=module.port))
    await out.connect()
    try:
        await out.activate()
        await out.set_output(0.5, True)
        s = power_status(out)
        assert s["state"] == "on" and s["enable"] is True and s["level"] == pytest.approx(0.5, abs=1e-4)
        assert 0.0 <= s["age_s"] < 0.5
        assert power_status(out, now=time.monotonic() + STALE_S + 0.5)["state"] == "unknown"  # an old read is not now
        module.module.silent = True  # the cable is pulled: the module hears and answers nothing
        with pytest.raises(DeviceError):
            await out.set_output(0.5, True)
        await asyncio.sleep(0.25)  # its host watchdog has turned its outputs off meanwhile
        assert not module.module.powered
        assert out.output == (0.5, True)  # the last value written and confirmed: what main showed
        s = power_status(out)
        assert s["state"] == "unknown" and s["level"] is None and s["enable"] is None, s
        assert "link is down" in s["why"]
        assert "UNKNOWN" in render_status({"power": s}) and "ON" not in render_status({"power": s})
        level, enable, _ = power_row(out)
        assert math.isnan(level) and math.isnan(enable)
    finally:
        await out.close()


@pytest.fixture
def module_proc(tmp_path):
    """The module in its own process (the cycle watchdog's own connection needs it answering
    while the daemon's loop is busy starting), with its knobs on stdin."""
    log = tmp_path / "module.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "simroom.devices.modbus_module", "--log", str(log)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    info = json.loads(proc.stdout.readline())
    yield proc, info["port"], log
    proc.stdin.close()
    proc.wait(timeout=10)


def _cfg(port: int, recordings) -> object:
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": port}
    d["recording"]["directory"] = str(recordings)
    return parse_config(d)


async def test_a_pulled_cable_shows_unknown_in_status_watch_and_the_recording(module_proc, tmp_path):
    proc, port, log = module_proc
    svc = Service(_cfg(port, tmp_path))
    seen: dict = {}

    async def during(s: Service) -> None:
        await s.set_recording(True)
        await asyncio.sleep(0.5)
        st = s.ops.status()["power"]
        seen["before"] = st
        seen["cycles_before"] = s.session_recorder.cycles
        proc.stdin.write("silent on\n")
        proc.stdin.flush()
        t_end = time.monotonic() + 5
        while s.ops.status()["power"]["state"] != "unknown" and time.monotonic() < t_end:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        seen["after"] = s.ops.status()
        seen["file"] = (await s.set_recording(False))["recording"]["file"]
        s.stop_event.set()  # done: no need to wait out the duration

    # a long enough duration that a loaded machine's slow detection is not cut short by the
    # service's own shutdown closing the recording first (CI once saw {"recording": None})
    assert await run_service(svc, 30.0, during) == 0
    await asyncio.get_running_loop().shutdown_default_executor()  # the recorder's open and close threads
    before, after = seen["before"], seen["after"]
    assert before["state"] == "off" and before["enable"] is False and before["age_s"] < 0.5, before
    assert after["power"]["state"] == "unknown", after["power"]
    assert after["power"]["level"] is None and after["power"]["enable"] is None
    assert after["mode"] == "DISARMED"
    text = render_status(after)  # what `niuts ctl status` and `watch` print
    assert "power UNKNOWN" in text
    c = read_session(seen["file"])["cycles"]
    before = slice(0, seen["cycles_before"])  # a loaded machine may time a write out: unknown, rightly
    assert np.isfinite(c["power_level"][before]).mean() > 0.5
    assert np.nanmedian(c["power_age_ms"][before]) < 500
    assert np.isnan(c["power_level"][-1]) and np.isnan(c["power_enable"][-1])


def test_the_report_marks_the_time_the_power_was_unknown(tmp_path):
    pytest.importorskip("matplotlib")
    import h5py

    from niuts_daemon.records.report import plot

    n = 100
    path = tmp_path / "s.h5"
    cfg = parse_config(tomllib.loads(DEFAULT_CONFIG.read_text()))
    with h5py.File(path, "w") as f:
        g = f.create_group("cycles")
        t = np.arange(n) / 30.0
        cols = {"t": t, "mode": np.zeros(n), "servo_error_mm": np.zeros(n), "true_error_mm": np.full(n, np.nan)}
        level = np.where(np.arange(n) < 60, 0.0, np.nan)  # the link went down at cycle 60
        cols |= {"power_level": level, "power_enable": level}
        for a in "xyz":
            cols[f"target_{a}"] = cols[f"focus_{a}"] = np.zeros(n)
        for p in cfg.imaging.planes:
            cols[f"score_{p.name}"] = np.ones(n)
        for k, v in cols.items():
            g.create_dataset(k, data=v)
        f.attrs["config"] = cfg.model_dump_json()
        f.attrs["planes"] = '["center", "lateral"]'
    r = plot(path, tmp_path / "s.png")
    assert r["power_unknown_s"] == pytest.approx(40 / 30.0, abs=0.05)


async def test_an_enable_our_trip_line_turned_off_before_the_read_back_is_that_off_not_a_fault(module):
    """The cycle watchdog's trip line (the early screen, a drive's EMCY) sends the enable off on
    its own connection while a write of the main output is between its writes and its
    read-back: the read-back finds the enable off. That is the module doing what it was told,
    last: the output is off, and nothing is faulted. An enable found off with no trip of ours
    since the write began is still a fault."""
    out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=module.port))
    await out.connect()
    try:
        await out.activate()
        trips: list[float] = []
        real_write_coil = out.client.write_coil

        async def write_then_tripped(*a, **kw):  # turning on writes the level, then the enable
            r = await real_write_coil(*a, **kw)
            trips.append(time.monotonic())
            module.module._set_outputs(enable=False, why="trip line")  # what the trip line's write does
            return r

        out.client.write_coil = write_then_tripped
        level0s: list[float] = []
        out.off_elsewhere_t = lambda: trips[-1] if trips else None
        out.level0_elsewhere_t = lambda: level0s[-1] if level0s else None
        await out.set_output(0.5, True)
        assert out.output == (0.5, False) and out.state.value == "active"
        assert not module.module.powered
        # the trip line's two writes straddling ours: its enable off before our enable, its
        # level 0 after our level; the module holds level 0 with the enable on: no power, no fault
        await out.set_output(0.0, False)
        calls = 0

        async def straddled(*a, **kw):
            nonlocal calls
            calls += 1
            trips.append(time.monotonic())
            module.module._set_outputs(enable=False, why="trip line")  # the trip's enable off
            r = await real_write_coil(*a, **kw)  # our enable on
            module.module._set_outputs(level=0, why="trip line")  # the trip's level 0
            level0s.append(time.monotonic())
            return r

        out.client.write_coil = straddled
        await out.set_output(0.5, True)
        assert calls == 1 and out.output == (0.0, True) and out.state.value == "active"
        assert not module.module.powered
        out.client.write_coil = write_then_tripped  # an enable found off, no off of ours since
        out.off_elsewhere_t = lambda: time.monotonic() - 10.0
        with pytest.raises(DeviceError, match="does not match"):
            await out.set_output(0.5, True)
        assert out.state.value == "fault"
    finally:
        await out.close()


async def test_a_level_found_0_that_no_level_0_of_ours_explains_is_a_fault(module):
    """Only our enable off went out while the write was in flight, yet the level reads back 0
    with the enable on: the module did not keep our level, whatever our line did to the
    enable. Each part found off must be one our trip line sent."""
    out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=module.port))
    await out.connect()
    try:
        await out.activate()
        trips: list[float] = []
        out.off_elsewhere_t = lambda: trips[-1] if trips else None
        out.level0_elsewhere_t = lambda: None
        real_write_coil = out.client.write_coil

        async def level_lost(*a, **kw):
            trips.append(time.monotonic())  # our enable off, sent meanwhile
            r = await real_write_coil(*a, **kw)
            module.module._set_outputs(level=0, why="a module that dropped the level")
            return r

        out.client.write_coil = level_lost
        with pytest.raises(DeviceError, match="does not match"):
            await out.set_output(0.5, True)
        assert out.state.value == "fault"
    finally:
        await out.close()
