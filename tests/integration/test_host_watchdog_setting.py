"""The output module's host watchdog cannot be configured away: a timeout under one unit is
refused by ``niuts config check`` with the reason, the register is written rounded down, and a
module that loses its setting (a reboot) or goes safe by itself faults the output."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import tomllib

import pytest
import tomli_w

from drivers.power.modbus import ModbusPowerOutput
from niuts_daemon.config import ModbusPowerBackend
from niuts_daemon.errors import DeviceError
from simroom.devices.modbus_module import OutputModule, SimModbusModule
from tests.paths import DEFAULT_CONFIG, REPO


def test_config_check_refuses_a_timeout_that_rounds_to_zero_units(tmp_path):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["hifu"]["output"] = {"backend": "modbus", "watchdog_unit_ms": 100.0, "watchdog_timeout_ms": 50.0}
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(d))
    r = subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "config", "check", str(path)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert r.returncode == 1
    assert "rounds down to 0" in r.stderr and "host watchdog off" in r.stderr


def test_the_register_is_written_rounded_down():
    assert ModbusPowerBackend(watchdog_unit_ms=100.0, watchdog_timeout_ms=150.0).watchdog_raw == 1  # 100 ms, not 200
    assert ModbusPowerBackend(watchdog_unit_ms=100.0, watchdog_timeout_ms=100.0).watchdog_raw == 1
    assert ModbusPowerBackend(watchdog_unit_ms=1.0, watchdog_timeout_ms=100.0).watchdog_raw == 100
    with pytest.raises(ValueError, match="more than the register holds"):
        ModbusPowerBackend(watchdog_unit_ms=0.1, watchdog_timeout_ms=9000.0)


async def _active(sim, **kw) -> ModbusPowerOutput:
    out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=sim.port, watchdog_check_s=0.05, **kw))
    await out.connect()
    await out.activate()
    await out.set_output(0.5, True)
    return out


async def test_a_module_that_lost_its_watchdog_setting_faults_the_output():
    sim = await SimModbusModule(OutputModule(watchdog_unit_ms=100.0)).start()
    out = await _active(sim, watchdog_unit_ms=100.0, watchdog_timeout_ms=150.0)
    try:
        assert sim.module.watchdog == 1
        sim.module.watchdog = 0  # it rebooted: the register is back to "off"
        await asyncio.sleep(0.1)
        with pytest.raises(DeviceError, match="lost its setting"):
            await out.set_output(0.5, True)
        assert out.state.value == "fault" and not out.watchdog_confirmed
    finally:
        await out.close()
        await sim.stop()


async def test_a_module_that_went_safe_by_itself_faults_the_output():
    sim = await SimModbusModule(OutputModule()).start()
    out = await _active(sim)
    try:
        sim.module.tripped = True  # its host watchdog acted between two of our writes
        sim.module._set_outputs(0, False, why="host_watchdog")
        await asyncio.sleep(0.1)
        with pytest.raises(DeviceError, match="tripped"):
            await out.set_output(0.5, True)
        assert out.state.value == "fault"
    finally:
        await out.close()
        await sim.stop()
