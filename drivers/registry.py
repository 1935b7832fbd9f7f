"""Backends by name, one registration each, imported lazily; the context the backends of one daemon share.

Every backend is registered once, in :data:`BACKENDS`: its device kind, its name (the
``backend`` key of the configuration), its configuration model and where its class lives
(``"module:Class"``). The daemon's configuration composes its discriminated unions from this
table (:func:`config_union`), and :func:`create` builds a backend from it. The models import
nothing but pydantic; a backend module is imported only when a configuration names it, so a
machine without a vendor library (python-can's PCAN DLL, a V4L2 device) still runs the rest.
"""

from __future__ import annotations

import asyncio
import importlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

from pydantic import Field

from drivers.focus.config import SimFocusBackend, UartFocusBackend
from drivers.imaging.config import IgtlFramesBackend, ReplayFramesBackend, SimFramesBackend, V4l2FramesBackend
from drivers.motion.config import CanBusConfig, Cia402AxisBackend, SclAxisBackend, SimAxisBackend
from drivers.power.config import ModbusPowerBackend, SimPowerBackend
from drivers.settings import Model

Kind = Literal["frames", "axis", "power", "focus"]


@dataclass(frozen=True)
class Registration:
    """One backend: the kind of device, its name in the configuration, its model, its class."""

    kind: Kind
    name: str
    config: type[Model]
    target: str  # "module:Class", imported on first use


BACKENDS: tuple[Registration, ...] = (
    Registration("frames", "sim", SimFramesBackend, "drivers.imaging.sim:SimFrameSource"),
    Registration("frames", "replay", ReplayFramesBackend, "drivers.imaging.replay:ReplaySource"),
    Registration("frames", "v4l2", V4l2FramesBackend, "drivers.imaging.v4l2:V4l2Source"),
    Registration("frames", "igtl", IgtlFramesBackend, "drivers.imaging.igtl:IgtlSource"),
    Registration("axis", "sim", SimAxisBackend, "drivers.motion.sim:SimAxis"),
    Registration("axis", "cia402", Cia402AxisBackend, "drivers.motion.canopen_axis:Cia402Axis"),
    Registration("axis", "scl", SclAxisBackend, "drivers.motion.scl:SclAxis"),
    Registration("power", "sim", SimPowerBackend, "drivers.power.sim:SimPowerOutput"),
    Registration("power", "modbus", ModbusPowerBackend, "drivers.power.modbus:ModbusPowerOutput"),
    Registration("focus", "sim", SimFocusBackend, "drivers.focus.sim:SimFocusDriver"),
    Registration("focus", "uart", UartFocusBackend, "drivers.focus.uart:UartFocusDriver"),
)


def _check(table: tuple[Registration, ...]) -> None:
    """A registration's name must be its model's ``backend`` tag, and unique within its kind."""
    seen: set[tuple[str, str]] = set()
    for r in table:
        tag = r.config.model_fields["backend"].default
        if tag != r.name:
            raise ValueError(f"{r.kind} backend {r.name!r}: its model {r.config.__name__} has backend = {tag!r}")
        if (r.kind, r.name) in seen:
            raise ValueError(f"{r.kind} backend {r.name!r} is registered twice")
        seen.add((r.kind, r.name))


_check(BACKENDS)


def registrations(kind: str) -> tuple[Registration, ...]:
    """The backends of one kind of device, in registration order."""
    return tuple(r for r in BACKENDS if r.kind == kind)


def config_union(kind: Kind) -> Any:
    """The configuration's type for a device of ``kind``: its backends' models, told apart by ``backend``."""
    models = tuple(r.config for r in registrations(kind))
    return Annotated[Union[models], Field(discriminator="backend")]  # noqa: UP007 (a runtime tuple of models)


def backend_class(kind: str, name: str) -> type:
    """Import and return the class implementing backend ``name`` of device ``kind``."""
    found = [r for r in registrations(kind) if r.name == name]
    if not found:
        known = ", ".join(sorted(r.name for r in registrations(kind)))
        raise LookupError(f"no {kind} backend named {name!r} (known: {known})")
    module, _, cls = found[0].target.partition(":")
    return getattr(importlib.import_module(module), cls)


def create(kind: Kind, cfg: Model, spec: object, ctx: DeviceContext) -> Any:
    """The backend ``cfg`` names (its ``backend`` key), built from its own model and ``spec``."""
    return backend_class(kind, cfg.backend)(cfg, spec, ctx)  # type: ignore[attr-defined]


class DeviceContext:
    """Resources shared by the backends of one daemon: CAN buses, the simulated room's link.

    ``room_config`` is what the simulated room is started with (the daemon's whole
    configuration as plain data: the room reads its own sections from it); the drivers do not
    look into it.
    """

    def __init__(self, room_config: Mapping[str, Any] | None = None, startup_timeout_s: float = 20.0):
        self.room_config = room_config
        self.startup_timeout_s = startup_timeout_s
        self._room: Any = None
        self._room_lock = asyncio.Lock()
        self._buses: dict[tuple[str, str], Any] = {}
        #: called by the control cycle once per cycle, after its writes (the CAN master's SYNC
        #: and heartbeat): a hung cycle stops them
        self.cycle_hooks: list[Callable[[], None]] = []
        #: called every 10 ms while the cycle is alive but waiting for frames (the CAN
        #: master's heartbeat alone: a late frame is not a dead master)
        self.alive_hooks: list[Callable[[], None]] = []

    async def can_bus(self, bus_cfg: CanBusConfig) -> Any:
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

    async def room(self) -> Any:
        """The simulated room, started once on first use (concurrent callers wait for it)."""
        async with self._room_lock:
            if self._room is None:
                from drivers.roomlink.link import RoomLink

                if self.room_config is None:
                    raise ValueError("a sim backend needs the simulated room: this context was given no room_config")
                room = RoomLink(json.dumps(self.room_config), self.startup_timeout_s)
                await room.start()
                self._room = room
        return self._room

    async def close(self) -> None:
        """Close the simulated room, if one was started. Safe to call again."""
        if self._room is not None:
            room, self._room = self._room, None
            await room.close()
