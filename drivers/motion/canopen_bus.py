"""One CAN bus shared by the CANopen drives on it: the python-can connection (any interface
python-can has), the blocking SDO work kept off the event loop, and the master's own
heartbeat and SYNC, sent once per control cycle by the cycle itself.

The heartbeat (0x700 + master node id, state OPERATIONAL) is produced by :meth:`end_cycle`,
which the control cycle calls after writing its setpoints, never by a timer: when the cycle
hangs the heartbeat stops, and every drive's heartbeat consumer (0x1016) stops its axis on its
own (0x6007) within ``master_heartbeat_consumer_ms``. While the cycle waits for frames,
:meth:`alive` sends the heartbeat alone every ``master_heartbeat_ms`` (10 ms by default, with
the drives' consumer time at 30 ms: three periods, so the cycle's own work between two
heartbeats is not a loss, and a stopped master is found within 30 ms).
"""

from __future__ import annotations

import asyncio
import functools
import time
from concurrent.futures import ThreadPoolExecutor

import canopen
import structlog

from drivers.errors import DeviceError
from drivers.motion.config import CanBusConfig

log = structlog.get_logger("canbus")

NMT_OPERATIONAL = 0x05


class CanBus:
    """A canopen Network on one python-can bus, with a one-thread executor for SDO."""

    def __init__(self, cfg: CanBusConfig):
        self.cfg = cfg
        self.name = f"can:{cfg.interface}:{cfg.channel}"
        self.network = canopen.Network()
        self._exec: ThreadPoolExecutor | None = None
        self._users = 0
        self._lock = asyncio.Lock()
        self.connected = False
        self.cycles = 0
        self._t_alive = 0.0

    async def run(self, fn, *args, **kwargs):
        """Run blocking canopen work (SDO transfers, connecting) in the bus's own thread."""
        if self._exec is None:
            raise DeviceError(self.name, "bus is not open")
        return await asyncio.get_running_loop().run_in_executor(self._exec, functools.partial(fn, *args, **kwargs))

    async def acquire(self) -> CanBus:
        """Open the bus on first use; every user calls :meth:`release` once."""
        async with self._lock:
            if not self.connected:
                self._exec = ThreadPoolExecutor(1, thread_name_prefix=f"canbus-{self.cfg.channel}")
                try:
                    await self.run(self._connect)
                except Exception as exc:
                    self._exec.shutdown(wait=False)
                    self._exec = None
                    raise DeviceError(self.name, f"cannot open the CAN interface: {exc}") from exc
                self.connected = True
                log.info("can_bus_open", bus=self.name)
            self._users += 1
        return self

    def _connect(self) -> None:
        """Open the interface (in the bus's thread). An slcan adapter is opened as
        :class:`~drivers.motion.slcan.BulkSlcanBus`: python-can's own reads it a byte a call and
        polls it every millisecond while it is quiet, a thread that wants the interpreter lock
        a thousand times a second beside the control cycle."""
        c = self.cfg
        if c.interface == "slcan":
            from drivers.motion.slcan import BulkSlcanBus

            bus = self.network.bus = BulkSlcanBus(channel=c.channel, bitrate=c.bitrate, **c.options)
            try:
                self.network.connect()
            except Exception:
                self.network.bus = None
                try:
                    bus.shutdown()
                except Exception as exc:  # the connect's error is the one to report
                    log.warning("can_bus_close_failed", bus=self.name, error=str(exc))
                raise
            return
        self.network.connect(interface=c.interface, channel=c.channel, bitrate=c.bitrate, **c.options)

    def end_cycle(self) -> None:
        """Once per control cycle, after the setpoints: SYNC (the drives take their targets)
        and the master's heartbeat."""
        if not self.connected:
            return
        self.network.send_message(0x80, b"")
        self.network.send_message(0x700 + self.cfg.master_node_id, bytes([NMT_OPERATIONAL]))
        self._t_alive = time.monotonic()
        self.cycles += 1

    def alive(self) -> None:
        """While the cycle is alive but waiting (for frames): the master's heartbeat only, every
        ``master_heartbeat_ms``. A hung process sends neither, and the drives fault on their own."""
        now = time.monotonic()
        # the cycle calls this every 10 ms of its wait: a call a little early (timer rounding)
        # must not skip a heartbeat, which would double the gap the drives' consumer sees
        if not self.connected or now - self._t_alive < 0.8 * self.cfg.master_heartbeat_ms / 1000.0:
            return
        self._t_alive = now
        self.network.send_message(0x700 + self.cfg.master_node_id, bytes([NMT_OPERATIONAL]))

    async def release(self) -> None:
        """One user is done; the last one closes the bus."""
        async with self._lock:
            self._users -= 1
            if self._users > 0 or not self.connected:
                return
            self.connected = False
            try:
                await self.run(self.network.disconnect)
            except Exception as exc:  # closing must not fail
                log.warning("can_bus_close_failed", bus=self.name, error=str(exc))
            ex, self._exec = self._exec, None
            ex.shutdown(wait=True)  # its one thread is idle: the join is immediate
            log.info("can_bus_closed", bus=self.name)
