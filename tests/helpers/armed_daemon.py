"""The real daemon (Service), armed and fired as an operator would, for the kill benchmark:
``python -m tests.helpers.armed_daemon CONFIG.json`` prints "on" when the HIFU output is on,
then runs until it is killed or stopped (SIGTERM / SIGINT: its orderly stop)."""

from __future__ import annotations

import asyncio
import sys
import time

from niuts_daemon import logs
from niuts_daemon.config import Config
from niuts_daemon.service import Service


async def main(path: str) -> int:
    cfg = Config.model_validate_json(open(path).read())
    logs.configure("json", "error")
    svc = Service(cfg)
    task = asyncio.create_task(svc.run(handle_signals=True))
    while svc.cycle.latest is None:
        await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)
    while not svc.power.output[1]:
        svc.supervisor.acknowledge()
        if svc.power.state.value == "inactive":
            await svc.power.activate()
        if svc.supervisor.mode.value == "DISARMED":
            svc.supervisor.arm(time.monotonic())
        if svc.supervisor.mode.value == "ARMED":
            svc.supervisor.fire(time.monotonic())
        await asyncio.sleep(0.05)
    print("on", flush=True)
    return await task


if __name__ == "__main__":
    sys.exit(asyncio.run(main(sys.argv[1])))
