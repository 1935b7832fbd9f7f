"""An axis of the simulated room: follows its setpoint at once, within its speed limit."""

from __future__ import annotations

import time
from typing import Any

from drivers.base import AxisSpec, DeviceState
from drivers.errors import DeviceError
from drivers.motion.axis import AxisBase
from drivers.motion.config import SimAxisBackend
from drivers.registry import DeviceContext


class SimAxis(AxisBase):
    """Simplest honest axis: the room moves it toward the setpoint at up to its max speed."""

    def __init__(self, cfg: SimAxisBackend, spec: AxisSpec, ctx: DeviceContext):
        self.cfg = cfg
        self.spec = spec
        self.name = f"axis:{spec.joint}"
        self.joint = spec.joint
        self._ctx = ctx
        self._room: Any = None
        self._active_since = 0.0

    async def connect(self) -> None:
        """Start (or join) the simulated room and check it has this joint's axis."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._room = await self._ctx.room()
        self._room.on_lost(self._fault)
        if self.joint not in self._room.status.get("axes", {}):
            raise DeviceError(self.name, "the simulated room has no such axis")
        self._set_state(DeviceState.INACTIVE)

    def actual(self) -> tuple[float, float]:
        """The room's last reported position of this axis and the report's time."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE, DeviceState.FAULT)
        pos, _enabled = self._room.status["axes"][self.joint]
        return float(pos), self._room.status["t"]

    @property
    def healthy(self) -> tuple[bool, str]:
        """Faulted when the room link is lost, or the room reports the enabled axis disabled."""
        if self._state is DeviceState.FAULT:
            return False, self.fault_reason or "fault"
        if self._room is None:
            return False, "not connected"
        # a report snapshotted before the enable was sent says nothing about the enabled drive
        fresh = self._room.status.get("t", 0.0) > self._active_since
        if self._state is DeviceState.ACTIVE and fresh and not self._room.status["axes"][self.joint][1]:
            return False, "drive reports disabled"
        return True, ""

    def command(self, setpoint: float) -> None:
        """Send the setpoint to the room (finite; the room's axis holds no range of its own)."""
        self._require(DeviceState.ACTIVE)
        self._guard(setpoint, within_range=False)
        self._room.send({"op": "axis", "joint": self.joint, "setpoint": float(setpoint)})

    async def activate(self) -> None:
        """Enable the room's axis (a request the room confirms)."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        self._active_since = time.monotonic()
        await self._room.request({"op": "axis", "joint": self.joint, "enable": True}, timeout=1.0)
        self._set_state(DeviceState.ACTIVE)

    async def deactivate(self) -> None:
        """Disable the room's axis (it stops where it is)."""
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)
            if self._room.connected:
                await self._room.request({"op": "axis", "joint": self.joint, "enable": False}, timeout=1.0)

    async def close(self) -> None:
        """Disable the axis if enabled, then CLOSED."""
        if self._state is DeviceState.ACTIVE:
            try:
                await self.deactivate()
            except Exception:  # closing must not fail; the room stops the axis when it goes
                pass
        self._set_state(DeviceState.CLOSED)
