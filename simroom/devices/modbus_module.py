"""A simulated analog-output module for the HIFU amplifier, as a real Modbus TCP server
(pymodbus) on 127.0.0.1, or a Modbus RTU server on a pty: the register map of :class:`niuts_daemon.config.ModbusPowerBackend`,
read-back of every output, and the module's own **host watchdog**.

* Holding register ``level_register``: the drive level, 0 .. ``level_full_scale`` (raw).
* Coil ``enable_coil``: the amplifier enable.
* Holding register ``watchdog_register``: the host watchdog timeout in ``watchdog_unit_ms``
  (0 = off). While it is on, any request resets the timer; when no request comes for the
  timeout, the module sets its outputs to the safe state (level 0, enable off) on its own and
  sets discrete input ``watchdog_tripped_input`` until the next write of an output.
* Every change of the outputs is logged with its CLOCK_MONOTONIC time (system-wide, so another
  process can compare it with its own clock) in :attr:`log`, and as JSON lines to ``log_path``.

Fault knobs: :attr:`fail_writes` (writes answer a Modbus exception), :attr:`stuck_level`
(the level register ignores writes and reads back that value: a read-back mismatch),
:attr:`silent` (no answers at all).

    python -m simroom.devices.modbus_module [--port 0 | --rtu] [--log FILE] [--fifo PRIO]

prints ``{"host": .., "port": ..}`` (or ``{"rtu": PATH}``), with ``"sched"`` (the scheduling
it got), and serves until SIGTERM or stdin closes. ``--fifo``: run at SCHED_FIFO, the way a
module answers as dedicated hardware does rather than as a Python process waiting for a CPU
on a busy machine (falls back to normal scheduling, and says so, where that is not allowed). Knobs on stdin,
one per line: ``fail on|off``, ``stuck on|off``, ``silent on|off``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import SimData, SimDevice

if TYPE_CHECKING:
    from simroom.devices.pty import NullModem

FC_READ_COILS, FC_READ_DI, FC_READ_HR, FC_READ_IR = 1, 2, 3, 4
FC_WRITE_COIL, FC_WRITE_HR, FC_WRITE_COILS, FC_WRITE_HRS = 5, 6, 15, 16


class OutputModule:
    """The module's state and behaviour; :class:`SimModbusModule` serves it."""

    def __init__(
        self,
        *,
        level_register=0,
        enable_coil=0,
        watchdog_register=100,
        watchdog_tripped_input=0,
        watchdog_unit_ms=1.0,
        level_full_scale=32767,
        log_path: str | None = None,
    ):
        self.level_register, self.enable_coil = level_register, enable_coil
        self.watchdog_register, self.watchdog_tripped_input = watchdog_register, watchdog_tripped_input
        self.unit_ms = watchdog_unit_ms
        self.full_scale = level_full_scale
        self.level = 0
        self.enable = False
        self.watchdog = 0
        self.tripped = False
        self.last_request = time.monotonic()
        self.log: list[dict] = []
        self._log_file = open(log_path, "a", buffering=1) if log_path else None
        self.fail_writes = False
        self.stuck_level: int | None = None
        self.silent = False
        self._record("start")

    def _record(self, why: str) -> None:
        e = {"t": time.monotonic(), "level": self.level, "enable": self.enable, "why": why}
        self.log.append(e)
        if self._log_file:
            self._log_file.write(json.dumps(e) + "\n")

    def _set_outputs(self, level: int | None = None, enable: bool | None = None, why: str = "write") -> None:
        old = (self.level, self.enable)
        if level is not None:
            self.level = level
        if enable is not None:
            self.enable = enable
        if (self.level, self.enable) != old:
            self._record(why)

    @property
    def powered(self) -> bool:
        """Level above zero with the enable on."""
        return self.enable and self.level > 0

    def check_watchdog(self, now: float) -> None:
        """Trip the host watchdog when no request came within its timeout."""
        if self.watchdog and not self.tripped and now - self.last_request > self.watchdog * self.unit_ms / 1000.0:
            self.tripped = True
            self._set_outputs(0, False, why="host_watchdog")

    # -- the Modbus data model -----------------------------------------------------------
    def get(self, fc: int, address: int, count: int):
        """Read ``count`` values of the data block function ``fc`` addresses."""
        fc = {
            FC_WRITE_COIL: FC_READ_COILS,
            FC_WRITE_COILS: FC_READ_COILS,
            FC_WRITE_HR: FC_READ_HR,
            FC_WRITE_HRS: FC_READ_HR,
        }.get(fc, fc)  # a write's reply echoes what is stored now
        out = []
        for a in range(address, address + count):
            if fc == FC_READ_HR and a == self.level_register:
                out.append(self.level)
            elif fc == FC_READ_HR and a == self.watchdog_register:
                out.append(self.watchdog)
            elif fc == FC_READ_COILS and a == self.enable_coil:
                out.append(self.enable)
            elif fc == FC_READ_DI and a == self.watchdog_tripped_input:
                out.append(self.tripped)
            else:
                return ExcCodes.ILLEGAL_ADDRESS
        return out

    def set(self, fc: int, address: int, values):
        """Write ``values`` (or refuse, with a Modbus exception code)."""
        if self.fail_writes:
            return ExcCodes.DEVICE_FAILURE
        for a, v in zip(range(address, address + len(values)), values, strict=True):
            if fc in (FC_WRITE_HR, FC_WRITE_HRS) and a == self.level_register:
                if not 0 <= int(v) <= self.full_scale:
                    return ExcCodes.ILLEGAL_VALUE
                if self.stuck_level is None:
                    self._set_outputs(level=int(v))
                    self.tripped = False
            elif fc in (FC_WRITE_HR, FC_WRITE_HRS) and a == self.watchdog_register:
                self.watchdog = int(v)
            elif fc in (FC_WRITE_COIL, FC_WRITE_COILS) and a == self.enable_coil:
                self._set_outputs(enable=bool(v))
                self.tripped = False
            else:
                return ExcCodes.ILLEGAL_ADDRESS
        return None


class _Context:
    """pymodbus's datastore interface over an :class:`OutputModule`."""

    def __init__(self, module: OutputModule):
        self.m = module

    def device_ids(self):
        return [0]

    async def async_getValues(self, device_id, func_code, address, count=1):
        if not self.m.silent:  # a silent module (a pulled cable) hears nothing either
            self.m.last_request = time.monotonic()
        return self.m.get(func_code, address, count)

    async def async_setValues(self, device_id, func_code, address, values):
        if self.m.silent:
            return None
        self.m.last_request = time.monotonic()
        return self.m.set(func_code, address, values)


class SimModbusModule:
    """Serve an :class:`OutputModule` as Modbus TCP on 127.0.0.1 (port 0: any free port), or,
    with ``rtu=True``, as Modbus RTU on one end of a pty null-modem (:attr:`rtu_path` is the
    other end, the daemon's serial port)."""

    def __init__(self, module: OutputModule, port: int = 0, tick_s: float = 0.002, rtu: bool = False):
        self.module = module
        self.port = port
        self.tick_s = tick_s
        self.rtu = rtu
        self.rtu_path: str | None = None
        self._cable: NullModem | None = None
        self.server: ModbusTcpServer | ModbusSerialServer | None = None
        self._tick: asyncio.Task | None = None

    async def start(self) -> SimModbusModule:
        """Serve the module (TCP on loopback, or RTU on a null-modem pty)."""
        placeholder = SimDevice(0, simdata=[SimData(0, values=0)])
        if self.rtu:
            from simroom.devices.pty import NullModem

            self._cable = NullModem().start()
            self.rtu_path = self._cable.path_b
            self.server = ModbusSerialServer(
                placeholder, framer=FramerType.RTU, port=self._cable.path_a, baudrate=115200, trace_packet=self._trace
            )
        else:
            self.server = ModbusTcpServer(placeholder, address=("127.0.0.1", self.port), trace_packet=self._trace)
        # the module's own behaviour behind the real server; pymodbus annotates ``context`` as its own
        # context classes, but the server only calls device_ids/async_getValues/async_setValues on it
        self.server.context = _Context(self.module)  # type: ignore[assignment]
        await self.server.serve_forever(background=True)
        if not self.rtu and self.port == 0:
            # pymodbus annotates ``transport`` as asyncio.BaseTransport; a listening TCP server's is
            # the asyncio.Server, which has the sockets
            self.port = self.server.transport.sockets[0].getsockname()[1]  # type: ignore[attr-defined]
        self._tick = asyncio.create_task(self._watchdog_loop(), name="sim-modbus-watchdog")
        return self

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if self.module.silent:
            return b"" if sending else data
        return data

    async def _watchdog_loop(self) -> None:
        while True:
            self.module.check_watchdog(time.monotonic())
            await asyncio.sleep(self.tick_s)

    async def stop(self) -> None:
        """Stop serving."""
        if self._tick is not None:
            self._tick.cancel()
            try:
                await self._tick
            except asyncio.CancelledError:
                pass
        if self.server is not None:
            await self.server.shutdown()
        if self._cable is not None:
            self._cable.close()


async def _main(args, sched: str) -> int:
    sim = await SimModbusModule(OutputModule(log_path=args.log), port=args.port, rtu=args.rtu).start()
    where = {"rtu": sim.rtu_path} if args.rtu else {"host": "127.0.0.1", "port": sim.port}
    print(json.dumps({**where, "sched": sched}), flush=True)
    done = asyncio.Event()
    loop = asyncio.get_running_loop()
    for s in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(s, done.set)

    def command() -> None:
        line = sys.stdin.readline()
        if not line:
            done.set()
            return
        word, _, arg = line.strip().partition(" ")
        m = sim.module
        on = arg == "on"
        if word == "fail":
            m.fail_writes = on
        elif word == "stuck":  # the analog output fails: it drops to half and no longer follows its register
            if on:
                m.stuck_level = m.level // 2
                m.level = m.stuck_level
            else:
                m.stuck_level = None
        elif word == "silent":
            m.silent = on
        else:
            print(json.dumps({"error": f"unknown command {line.strip()!r}"}), flush=True)
            return
        m._record(f"knob {word} {arg}")
        print(json.dumps({"ok": word, "t": time.monotonic()}), flush=True)

    loop.add_reader(sys.stdin.fileno(), command)
    await done.wait()
    await sim.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the module until a signal (``python -m simroom.devices.modbus_module``)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument(
        "--rtu", action="store_true", help="Modbus RTU on a pty instead of TCP (prints the daemon's port path)"
    )
    ap.add_argument("--log", metavar="FILE", help="append every output change as a JSON line")
    ap.add_argument("--fifo", type=int, default=0, metavar="PRIO", help="run at SCHED_FIFO with this priority (1-99)")
    args = ap.parse_args(argv)
    if args.log:
        Path(args.log).parent.mkdir(parents=True, exist_ok=True)
    sched = "other"
    if args.fifo:
        try:  # before any thread or loop exists: all of them inherit it
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
            sched = f"fifo {args.fifo}"
        except (OSError, AttributeError) as exc:
            sched = f"other (SCHED_FIFO refused: {exc})"
    return asyncio.run(_main(args, sched))


if __name__ == "__main__":
    sys.exit(main())
