"""The real daemon (Service), armed and fired as an operator would, for the kill benchmark:
``python -m tests.helpers.armed_daemon CONFIG.json`` prints "on" when the HIFU output is on,
then runs until it is killed or stopped (SIGTERM / SIGINT: its orderly stop).

Commands on stdin, one per line (each answered on stdout):

* ``arm``: acknowledge, arm and fire again until the output is on; prints ``on``;
* ``gil``: the event loop makes a C call that holds the interpreter lock for 500 ms (libc's
  ``usleep`` through ``ctypes.PyDLL``, which keeps the lock), after printing ``gil T`` (T: the
  CLOCK_MONOTONIC time just before the call);
* ``block``: the event loop sleeps 300 ms (a stage that keeps the loop but not the interpreter
  lock), after printing ``block T``;
* ``faults``: prints ``faults [...]``, the latched faults, and the guard's state.

With ``control.socket`` in the config, the control socket (and the STOP socket beside it) is open.
"""

from __future__ import annotations

import asyncio
import ctypes
import json
import sys
import time

from niuts_daemon import logs
from niuts_daemon.config import Config
from niuts_daemon.service import Service


async def power_on(svc: Service) -> None:
    """Acknowledge, arm and fire until the output is on."""
    while not svc.power.output[1]:
        if svc.supervisor.faults:  # acknowledging disarms: only when something is latched
            svc.supervisor.acknowledge()
        if svc.power.state.value == "inactive":
            await svc.power.activate()
        if svc.supervisor.mode.value == "DISARMED":
            svc.supervisor.arm(time.monotonic())
        if svc.supervisor.mode.value == "ARMED":
            svc.supervisor.fire(time.monotonic())
        await asyncio.sleep(0.05)
    print("on", flush=True)


async def main(path: str) -> int:
    cfg = Config.model_validate_json(open(path).read())
    logs.configure("json", "error")
    svc = Service(cfg, control=cfg.control.socket is not None)
    task = asyncio.create_task(svc.run(handle_signals=True))
    loop = asyncio.get_running_loop()
    libc = ctypes.PyDLL(None)  # PyDLL: the call keeps the interpreter lock
    while svc.cycle.latest is None:
        if task.done():
            return task.result()
        await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)
    await power_on(svc)
    busy: set[asyncio.Task] = set()

    def command() -> None:
        line = sys.stdin.readline()
        if not line:
            loop.remove_reader(sys.stdin.fileno())
            return
        word = line.strip()
        if word == "arm":
            t = loop.create_task(power_on(svc))
            busy.add(t)
            t.add_done_callback(busy.discard)
        elif word == "gil":
            print(f"gil {time.monotonic()}", flush=True)
            libc.usleep(500_000)
        elif word == "block":
            print(f"block {time.monotonic()}", flush=True)
            time.sleep(0.3)
        elif word == "faults":
            guard = svc.guard.state if svc.guard is not None else None
            st = {"faults": sorted(svc.supervisor.faults), "guard": guard, "mode": svc.supervisor.mode.value}
            print(f"faults {json.dumps(st)}", flush=True)

    loop.add_reader(sys.stdin.fileno(), command)
    return await task


if __name__ == "__main__":
    sys.exit(asyncio.run(main(sys.argv[1])))
