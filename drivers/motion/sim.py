"""An axis of the simulated room: follows its setpoint at once, within its speed limit."""

from __future__ import annotations

import math
import time

from drivers.base import DeviceState
from drivers.lifecycle import LifecycleMixin
from niuts_daemon.config import AxisConfig
from drivers.errors import DeviceError


class SimAxis(LifecycleMixin):
    """Simplest honest axis: the room moves it toward the setpoint at up to its max speed."""

    def __init__(self, *, ctx, axis: AxisConfig):
        self.name = f"axis:{axis.joint}"
        self.joint = axis.joint
        self._ctx = ctx
        self._room = None
        self._active_since = 0.0

    async def connect(self) -> None:
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._room = await self._ctx.room()
        self._room.on_lost(self._fault)
        if self.joint not in self._room.status.get("axes", {}):
            raise DeviceError(self.name, "the simulated room has no such axis")
        self._set_state(DeviceState.INACTIVE)

    def actual(self) -> tuple[float, float]:
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE, DeviceState.FAULT)
        pos, _enabled = self._room.status["axes"][self.joint]
        return float(pos), self._room.status["t"]

    @property
    def healthy(self) -> tuple[bool, str]:
        if self._state is DeviceState.FAULT:
            return False, self.fault_reason or "fault"
        # a report snapshotted before the enable was sent says nothing about the enabled drive
        fresh = self._room.status.get("t", 0.0) > self._active_since
        if self._state is DeviceState.ACTIVE and fresh and not self._room.status["axes"][self.joint][1]:
            return False, "drive reports disabled"
        return True, ""

    def command(self, setpoint: float) -> None:
        self._require(DeviceState.ACTIVE)
        if not math.isfinite(setpoint):
            raise DeviceError(self.name, f"refusing non-finite setpoint {setpoint!r}")
        self._room.send({"op": "axis", "joint": self.joint, "setpoint": float(setpoint)})

    async def activate(self) -> None:
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        self._active_since = time.monotonic()
        await self._room.request({"op": "axis", "joint": self.joint, "enable": True}, timeout=1.0)
        self._set_state(DeviceState.ACTIVE)

    async def deactivate(self) -> None:
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)
            if self._room.connected:
                await self._room.request({"op": "axis", "joint": self.joint, "enable": False}, timeout=1.0)

    async def close(self) -> None:
        if self._state is DeviceState.ACTIVE:
            try:
                await self.deactivate()
            except Exception:  # closing must not fail; the room stops the axis when it goes
                pass
        self._set_state(DeviceState.CLOSED)
