"""A stand-in for the daemon's power path, for the kill test: connects the real Modbus power
driver, arms it, and keeps the output on (level 0.5, enable), writing every 30 ms as the cycle
does, until it is killed. Prints "on" once the first write is read back."""

from __future__ import annotations

import asyncio
import sys

from drivers.power.modbus import ModbusPowerOutput
from niuts_daemon import logs
from niuts_daemon.config import ModbusPowerBackend


async def main(port: int) -> None:
    logs.configure("json", "error")
    out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=port))
    await out.connect()
    await out.activate()
    await out.set_output(0.5, True)
    print("on", flush=True)
    while True:
        await asyncio.sleep(0.03)
        await out.set_output(0.5, True)


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1])))
