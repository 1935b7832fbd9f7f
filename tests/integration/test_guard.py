"""The guard process against whole-daemon faults: a real daemon (``tests.helpers.armed_daemon``)
in a process of its own on the simulated Modbus TCP module, armed and irradiating, then killed,
stopped or held inside a C call with the interpreter lock. In each case the module's log must
show power turned off by a write (the guard's), not by the module's own host watchdog, and
while the fault still holds."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
import tomllib

import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.guard import proc_state
from simroom.devices.modbus_module import OutputModule, SimModbusModule
from tests.paths import REPO


@pytest.fixture
async def module():
    sim = await SimModbusModule(OutputModule()).start()
    yield sim
    await sim.stop()


async def _armed_daemon(port: int, tmp_path, edit=None):
    """``tests.helpers.armed_daemon`` on the module at ``port``, still breathing, irradiating;
    ``edit(d)`` changes its configuration (a dict of config.toml) first."""
    d = tomllib.loads((REPO / "config.toml").read_text())
    d["sim"]["breathing_pp_mm"] = [0.0, 0.0, 0.0]
    d["sim"]["drift_mm"] = 0.0
    d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": port}
    if edit is not None:
        edit(d)
    path = tmp_path / "daemon.json"
    path.write_text(parse_config(d).model_dump_json())
    child = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "tests.helpers.armed_daemon",
        str(path),
        cwd=REPO,
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
    )
    line = await asyncio.wait_for(child.stdout.readline(), 90)
    assert line.strip() == b"on", line
    return child


async def _ask(child, cmd: str, want: str) -> str:
    child.stdin.write(cmd.encode() + b"\n")
    await child.stdin.drain()
    while True:
        line = (await asyncio.wait_for(child.stdout.readline(), 30)).decode()
        assert line, f"the daemon ended before answering {cmd!r}"
        if line.startswith(want):
            return line.strip()


async def _on_now(child, m: OutputModule) -> None:
    """Power on as the module itself says (a late frame on a busy machine may have turned it off)."""
    for _ in range(20):
        if m.powered:
            return
        await _ask(child, "arm", "on")
        await asyncio.sleep(0.1)
    assert m.powered, "the daemon could not be brought to irradiate"


def _first_off_after(m: OutputModule, t: float) -> dict | None:
    return next((e for e in m.log if e["t"] >= t and not (e["enable"] and e["level"] > 0)), None)


async def _finish(child) -> None:
    if child.returncode is None:
        child.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(child.wait(), 30)
        except TimeoutError:
            child.kill()
            await child.wait()


async def test_a_killed_daemon_is_turned_off_by_its_guard(module, tmp_path):
    child = await _armed_daemon(module.port, tmp_path)
    try:
        await _on_now(child, module.module)
        t = time.monotonic()
        child.send_signal(signal.SIGKILL)
        await child.wait()
        await asyncio.sleep(0.3)
        off = _first_off_after(module.module, t)
        assert off is not None and off["why"] == "write", module.module.log[-4:]  # not "host_watchdog"
    finally:
        await _finish(child)


async def test_a_stopped_daemon_is_turned_off_while_it_is_stopped_and_cannot_undo_it(module, tmp_path):
    child = await _armed_daemon(module.port, tmp_path)
    try:
        await _on_now(child, module.module)
        t = time.monotonic()
        child.send_signal(signal.SIGSTOP)
        await asyncio.sleep(0.5)
        off = _first_off_after(module.module, t)
        assert off is not None and off["why"] == "write"  # the host watchdog (100 ms) would say so
        child.send_signal(signal.SIGCONT)
        await asyncio.sleep(0.5)
        assert not module.module.powered  # the resumed daemon's writes cannot turn it back on
        st = json.loads((await _ask(child, "faults", "faults")).split(" ", 1)[1])
        assert "guard_tripped" in st["faults"]
    finally:
        await _finish(child)


async def test_a_c_call_holding_the_interpreter_lock_is_cut_short_by_the_guard(module, tmp_path):
    child = await _armed_daemon(module.port, tmp_path)
    try:
        await _on_now(child, module.module)
        t = float((await _ask(child, "gil", "gil")).split()[1])
        await asyncio.sleep(0.8)
        off = _first_off_after(module.module, t)
        assert off is not None and off["why"] == "write"
        assert off["t"] < t + 0.5, "power went off only after the lock was released (the in-process watchdog)"
        assert not module.module.powered
        st = json.loads((await _ask(child, "faults", "faults")).split(" ", 1)[1])
        assert "guard_tripped" in st["faults"]
    finally:
        await _finish(child)


def test_the_guard_imports_nothing_of_tracking_servo_or_cycle():
    code = "import sys, niuts_daemon.guard as g; g.Guard; import drivers.power.tripline; print('\\n'.join(sys.modules))"
    mods = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO).stdout
    loaded = set(mods.split())
    for bad in ("niuts_daemon.cycle", "niuts_daemon.stages", "niuts_daemon.service", "niuts_daemon.tracking"):
        assert bad not in loaded
    assert not any(m.startswith(("niuts_daemon.tracking", "niuts_daemon.robot", "safety")) for m in loaded)


def test_proc_state_reads_the_letter_after_the_command_name():
    assert proc_state(b"1234 (python3) S 1 1234") == "S"
    assert proc_state(b"1234 (a (b) c) T 1 1234") == "T"  # a command name with spaces and ')'
    with pytest.raises(ValueError):
        proc_state(b"garbage")
