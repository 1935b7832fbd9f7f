"""Backends by name, imported lazily, plus the context shared by the backends of one daemon.

A backend module is imported only when a configuration names it, so a machine without a
vendor library (python-can's PCAN DLL, a V4L2 device) still runs everything else.
"""

from __future__ import annotations

import asyncio
import importlib

from niuts_daemon.config import Config

#: kind -> backend name -> "module:Class"
BACKENDS: dict[str, dict[str, str]] = {
    "frames": {
        "sim": "drivers.imaging.sim:SimFrameSource",
        "replay": "drivers.imaging.replay:ReplaySource",
        "v4l2": "drivers.imaging.v4l2:V4l2Source",
        "igtl": "drivers.imaging.igtl:IgtlSource",
    },
    "axis": {
        "sim": "drivers.motion.sim:SimAxis",
        "cia402": "drivers.motion.canopen_axis:Cia402Axis",
        "scl": "drivers.motion.scl:SclAxis",
    },
    "power": {"sim": "drivers.power.sim:SimPowerOutput", "modbus": "drivers.power.modbus:ModbusPowerOutput"},
    "focus": {"sim": "drivers.focus.sim:SimFocusDriver", "uart": "drivers.focus.uart:UartFocusDriver"},
}


class DeviceContext:
    """Resources shared by the backends of one daemon (the simulated room's link)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self._room = None
        self._room_lock = asyncio.Lock()
        self._buses: dict = {}
        #: called by the control cycle once per cycle, after its writes (the CAN master's SYNC
        #: and heartbeat): a hung cycle stops them
        self.cycle_hooks: list = []
        #: called every 10 ms while the cycle is alive but waiting for frames (the CAN
        #: master's heartbeat alone: a late frame is not a dead master)
        self.alive_hooks: list = []

    async def can_bus(self, bus_cfg):
        """The CAN bus named by ``bus_cfg``, opened once and shared by the drives on it."""
        from drivers.motion.canopen_bus import CanBus

        key = (bus_cfg.interface, bus_cfg.channel)
        bus = self._buses.get(key)
        if bus is None:
            bus = self._buses[key] = CanBus(bus_cfg)
            self.cycle_hooks.append(bus.end_cycle)
            self.alive_hooks.append(bus.alive)
        elif bus.cfg != bus_cfg:
            raise ValueError(f"CAN bus {key} is configured twice with different settings")
        return await bus.acquire()

    async def room(self):
        """The simulated room, started once on first use (concurrent callers wait for it)."""
        async with self._room_lock:
            if self._room is None:
                from drivers.roomlink.link import RoomLink

                room = RoomLink(self.cfg)
                await room.start()
                self._room = room
        return self._room

    async def close(self) -> None:
        if self._room is not None:
            room, self._room = self._room, None
            await room.close()


def backend_class(kind: str, name: str):
    """Import and return the class implementing backend ``name`` of device ``kind``."""
    try:
        target = BACKENDS[kind][name]
    except KeyError:
        known = ", ".join(sorted(BACKENDS.get(kind, {})))
        raise LookupError(f"no {kind} backend named {name!r} (known: {known})") from None
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)


def create(kind: str, name: str, ctx: DeviceContext, **kwargs):
    """Instantiate backend ``name`` of ``kind``; ``kwargs`` go to its constructor."""
    return backend_class(kind, name)(ctx=ctx, **kwargs)
