"""STOP always gets through, through the real control socket: with the treatment record on a
full disk, with every client slot taken by idle connections, and by signal (SIGHUP too)."""

from __future__ import annotations

import asyncio
import os
import signal
import sys

from tests.integration.test_control import Client, _cfg, _with_service
from tests.paths import REPO


async def _irradiating(c: Client, svc) -> None:
    """Acknowledge, arm and fire (a late frame on a busy machine latches a fault now and then)."""
    for _ in range(50):
        await c.call({"id": "k", "cmd": "acknowledge"})
        if (await c.call({"id": "a", "cmd": "arm"}))["ok"] and (await c.call({"id": "f", "cmd": "fire"}))["ok"]:
            if svc.supervisor.mode.value == "IRRADIATING":
                return
        await asyncio.sleep(0.1)
    raise AssertionError(f"could not fire: {svc.supervisor.faults}")


async def test_stop_with_the_treatment_record_on_a_full_disk_answers_disarms_and_latches_record_failed(tmp_path):
    sock = tmp_path / "c.sock"
    d = _cfg(sock).model_dump()
    d["service"]["treatment_records"] = str(tmp_path / "records")
    from niuts_daemon.config import parse_config

    cfg = parse_config(d)

    async def body(svc):
        c = await Client.open(sock)
        await _irradiating(c, svc)
        full = os.open("/dev/full", os.O_WRONLY)
        os.dup2(full, svc.treatment_record._fd)  # the disk is full from now on
        os.close(full)
        r = await c.call({"id": "s", "cmd": "stop"})
        assert r["ok"] and r["result"]["mode"] == "DISARMED"
        assert svc.supervisor.mode.value == "DISARMED"
        assert "record_failed" in svc.supervisor.faults
        await asyncio.sleep(0.1)
        assert svc.power.output == (0.0, False)
        r = await c.call({"id": "k", "cmd": "acknowledge"})
        assert r["ok"] and svc.supervisor.mode.value == "DISARMED"
        r = await c.call({"id": "st", "cmd": "status"})  # the socket still serves
        assert r["ok"]
        c.close()

    await _with_service(cfg, body)


async def test_idle_clients_cannot_keep_a_stop_out(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock, max_clients=3, idle_timeout_s=30.0)

    async def body(svc):
        c = await Client.open(sock)
        await _irradiating(c, svc)
        idle = [await Client.open(sock) for _ in range(2)]  # every slot taken, nothing sent
        await asyncio.sleep(0.1)
        late = await Client.open(sock)
        r = await late.call({"id": "s", "cmd": "stop"})
        assert r["ok"] and svc.supervisor.mode.value == "DISARMED"
        other = await Client.open(sock)
        r = await other.call({"id": 1, "cmd": "status"})
        assert not r["ok"] and r["error"]["code"] == "busy" and "only STOP" in r["error"]["message"]
        for x in (c, *idle, late, other):
            x.close()

    await _with_service(cfg, body)


async def test_a_silent_connection_is_closed_after_the_idle_timeout(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock, idle_timeout_s=0.5)

    async def body(svc):
        c = await Client.open(sock)
        r = await c.read(timeout=5.0)
        assert r["error"]["code"] == "idle"
        assert await asyncio.wait_for(c.r.readline(), 5) == b""
        c.close()

    await _with_service(cfg, body)


async def test_sighup_goes_through_the_orderly_off_and_exits_0(tmp_path):
    child = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "niuts_daemon.cli",
        "run",
        "--duration",
        "120",
        "--no-control",
        cwd=REPO,
        stderr=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.DEVNULL,
    )
    try:
        while True:
            line = await asyncio.wait_for(child.stderr.readline(), 90)
            assert line, "the daemon ended before it was ready"
            if b'"ready"' in line:
                break
        child.send_signal(signal.SIGHUP)
        rest = await asyncio.wait_for(child.stderr.read(), 30)
        assert await child.wait() == 0
        assert b"SIGHUP" in rest
    finally:
        if child.returncode is None:
            child.kill()
            await child.wait()
