"""What is published is what was written, through the real service (issue 14): the HIFU output on
the simulated Modbus module (its own process, its own log), the control socket, the treatment
record. A focus link error whose handler runs while a power write is in flight must leave the
module off, and ``status`` over the socket and the treatment record must say off."""

from __future__ import annotations

import asyncio
import json
import time
import tomllib

from niuts_daemon.config import parse_config
from niuts_daemon.records.treatment import read
from niuts_daemon.service import Service
from tests.integration.test_control import Client
from tests.integration.test_power_safety import _fire, _module_log
from tests.integration.test_power_safety import module_proc as module_proc  # the fixture
from tests.paths import DEFAULT_CONFIG


async def test_a_focus_fault_during_the_power_write_leaves_the_module_off_and_status_says_so(module_proc, tmp_path):
    port, log = module_proc
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": port}
    d["service"]["treatment_records"] = str(tmp_path / "records")
    d["control"] = {"socket": str(tmp_path / "control.sock")}
    outs: list = []
    svc = Service(parse_config(d), on_outcome=outs.append, control=True)
    task = asyncio.create_task(svc.run())
    seen: dict = {}
    try:
        t_end = time.monotonic() + 60
        while svc.control is None or svc.cycle.latest is None:
            assert not task.done(), task.result()
            assert time.monotonic() < t_end, f"no cycle: {svc.supervisor.faults}"
            await asyncio.sleep(0.05)
        await _fire(svc)
        write = svc.power.set_output

        async def write_while_the_focus_fails(level: float, enable: bool) -> None:
            if enable and "t_fault" not in seen:  # the UART reader's callback runs while this write awaits
                seen["t_fault"] = time.monotonic()
                svc.focus._fault("port closed (USB-UART unplugged)")  # type: ignore[attr-defined]
                await asyncio.sleep(0.005)  # the handler's own off runs first; then the write lands
            await write(level, enable)

        svc.power.set_output = write_while_the_focus_fails  # type: ignore[method-assign]
        while "t_fault" not in seen:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)
        c = await Client.open(tmp_path / "control.sock")
        try:
            st = (await c.call({"cmd": "status", "id": 1}))["result"]
        finally:
            c.close()
        seen["status"] = st
        seen["log"] = _module_log(log)
    finally:
        svc.stop_event.set()
        await task
    st = seen["status"]
    assert "focus_fault" in st["faults"] and st["mode"] == "DISARMED"
    assert st["power"]["state"] == "off" and "fault_latched" in st["verdict"], (st["power"], st["verdict"])
    [cycle] = [o for o in outs if o.t_start <= seen["t_fault"] <= o.t_end]  # the cycle whose write was in flight
    assert not cycle.verdict.enable and "fault_latched" in cycle.verdict.reasons, cycle.verdict
    after = [e for e in seen["log"] if e["t"] > seen["t_fault"]]
    on_s = [b["t"] - a["t"] for a, b in zip(after, after[1:], strict=False) if a["enable"] and a["level"] > 0]
    assert after and not (after[-1]["enable"] and after[-1]["level"] > 0), "the module stayed on"
    # the write in flight may land (the module says so); that cycle's own off follows it, within its frame
    assert all(s < svc.cycle.period for s in on_s), (on_s, svc.cycle.period)
    [path] = (tmp_path / "records").glob("treatment-*.jsonl")
    power = [e for e in read(path) if e["event"] == "power" and e["t_mono"] > seen["t_fault"]]
    assert power and not power[-1]["enable"], json.dumps(power[-3:])
