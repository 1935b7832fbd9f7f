"""The STOP socket (``control-stop.sock`` beside the control socket): a thread of its own sends
the enable off the moment a STOP line arrives, whatever the event loop is doing; it takes
nothing but STOP, and no flood of connections keeps a STOP out."""

from __future__ import annotations

import asyncio
import json
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from niuts_daemon.operator.stop_socket import stop_socket_path
from simroom.devices.modbus_module import OutputModule, SimModbusModule
from tests.helpers.run import run_ctl
from tests.integration.test_control import Client, _cfg, _with_service
from tests.integration.test_guard import _armed_daemon, _finish, _first_off_after, _on_now
from tests.integration.test_stop_always import _irradiating


@pytest.fixture
async def module():
    sim = await SimModbusModule(OutputModule()).start()
    yield sim
    await sim.stop()


def _stop_line(path, rid="s", timeout=5.0) -> dict:
    """STOP over the STOP socket with a plain blocking socket (no event loop); its answer."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(json.dumps({"id": rid, "cmd": "stop"}).encode() + b"\n")
        return json.loads(s.makefile("rb").readline())


async def _in_thread(fn, *args):
    """``fn(*args)`` in a thread of its own, joined before returning (no executor left behind)."""
    with ThreadPoolExecutor(1) as pool:
        return await asyncio.wrap_future(pool.submit(fn, *args))


async def test_a_stop_on_the_stop_socket_turns_power_off_while_the_event_loop_is_busy(module, tmp_path):
    """The daemon's loop is held for 300 ms (a stage that keeps it); a STOP sent meanwhile must
    reach the module as a write while the loop is still held, not when it is free again (the
    control socket's STOP) nor by the cycle watchdog (set to 900 ms here)."""
    sock = tmp_path / "c.sock"

    def edit(d: dict) -> None:
        d["service"]["watchdog_ms"] = 900.0
        d.setdefault("guard", {})["enabled"] = False  # the guard would trip on the held loop's silence
        d["control"] = {"socket": str(sock)}

    child = await _armed_daemon(module.port, tmp_path, edit)
    m = module.module
    try:
        await _on_now(child, m)  # a late frame on a busy machine may have paused it
        child.stdin.write(b"block\n")
        await child.stdin.drain()
        t_block = float((await asyncio.wait_for(child.stdout.readline(), 10)).split()[1])
        await asyncio.sleep(0.05)
        t_stop = time.monotonic()
        reply = await _in_thread(_stop_line, stop_socket_path(sock))
        assert reply["ok"] and reply["result"]["mode"] == "DISARMED", reply
        await asyncio.sleep(0.2)
        off = _first_off_after(m, t_stop)
        assert off is not None and off["why"] == "write", m.log[-4:]
        assert off["t"] < t_block + 0.3, "power went off only once the loop was free"
        assert not m.powered
    finally:
        await _finish(child)


async def test_the_stop_socket_takes_only_stop_and_names_what_it_refuses(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock)

    async def body(svc):
        stop_path = stop_socket_path(sock)
        assert stop_path.is_socket() and (stop_path.stat().st_mode & 0o777) == cfg.control.mode
        c = await Client.open(stop_path)
        r = await c.call({"id": 1, "cmd": "arm"})
        assert not r["ok"] and r["error"]["code"] == "stop_only" and "arm" in r["error"]["message"]
        await c.send(b"{not json")
        r = await c.read()
        assert not r["ok"] and r["error"]["code"] == "not_json"
        await c.send({"id": 2, "cmd": "launch"})
        r = await c.read()
        assert not r["ok"] and r["error"]["code"] == "unknown_command"
        assert svc.supervisor.mode.value == "DISARMED"  # nothing of it changed anything
        ctl = await Client.open(sock)
        await _irradiating(ctl, svc)
        r = await c.call({"id": 3, "cmd": "stop"})
        assert r["ok"] and r["result"]["mode"] == "DISARMED"
        assert svc.supervisor.mode.value == "DISARMED" and svc.control.stop_socket.stops == 1
        await asyncio.sleep(0.1)
        assert svc.power.output == (0.0, False)
        for x in (c, ctl):
            x.close()

    await _with_service(cfg, body)


async def test_a_flood_of_idle_connections_cannot_keep_a_stop_out_of_the_stop_socket(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock, max_clients=2)

    async def body(svc):
        ctl = await Client.open(sock)
        await _irradiating(ctl, svc)
        stop_path = stop_socket_path(sock)
        idle = [await Client.open(stop_path) for _ in range(svc.control.stop_socket.max_conns + 8)]
        await asyncio.sleep(0.1)
        reply = await _in_thread(_stop_line, stop_path)
        assert reply["ok"] and reply["result"]["mode"] == "DISARMED", reply
        for x in (ctl, *idle):
            x.close()

    await _with_service(cfg, body)


async def test_niuts_ctl_stop_goes_through_the_stop_socket(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock)

    async def body(svc):
        ctl = await Client.open(sock)
        await _irradiating(ctl, svc)
        rc, out, err = await run_ctl(sock, "stop")
        assert rc == 0, err
        assert svc.supervisor.mode.value == "DISARMED" and svc.control.stop_socket.stops == 1
        ctl.close()

    await _with_service(cfg, body)
