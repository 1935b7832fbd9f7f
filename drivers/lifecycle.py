"""A small base class holding the lifecycle bookkeeping every backend shares."""

from __future__ import annotations

import asyncio
from typing import cast

import structlog

from drivers.base import Device, DeviceState, FaultHandler
from drivers.errors import DeviceError, DeviceNotConnected

log = structlog.get_logger("device")


class LifecycleMixin:
    """Tracks :class:`DeviceState` and logs its changes; subclasses do the I/O."""

    name: str
    _state: DeviceState = DeviceState.UNCONFIGURED
    fault_reason: str | None = None

    @property
    def state(self) -> DeviceState:
        """Where the device is in its lifecycle."""
        return self._state

    def _set_state(self, new: DeviceState, **why) -> None:
        if new is not self._state:
            log.info("device_state", device=self.name, old=self._state.value, new=new.value, **why)
            self._state = new

    #: called (on the event loop) with (device, reason) when the device faults: the service
    #: turns power off at once rather than at the next frame's cycle
    _on_fault: FaultHandler | None = None

    def set_fault_handler(self, handler: FaultHandler | None) -> None:
        """Have ``handler(device, reason)`` called (on the event loop) the moment the device faults."""
        self._on_fault = handler

    def _fault(self, reason: str) -> None:
        if self._state not in (DeviceState.FAULT, DeviceState.CLOSED):
            self.fault_reason = reason
            log.error("device_fault", device=self.name, reason=reason)
            self._state = DeviceState.FAULT
            if self._on_fault is not None:
                # the mixin is only used by device backends, which add connect(): a Device
                self._on_fault(cast(Device, self), reason)

    def _require(self, *states: DeviceState) -> None:
        if self._state not in states:
            if self._state in (DeviceState.UNCONFIGURED, DeviceState.CLOSED):
                raise DeviceNotConnected(self.name, f"is {self._state.value}")
            why = f": {self.fault_reason}" if self._state is DeviceState.FAULT else ""
            raise DeviceError(self.name, f"is {self._state.value}{why}, needs {'/'.join(s.value for s in states)}")

    async def activate(self) -> None:
        """Default: allowed to run once connected (backends that energise or move override)."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        self._set_state(DeviceState.ACTIVE)

    async def deactivate(self) -> None:
        """Default: nothing moves or energises; just INACTIVE again."""
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)

    async def reset_fault(self) -> None:
        """Default: a device with no way to recover from a fault keeps its state (FAULT)."""

    async def close(self) -> None:
        """Default: CLOSED (backends release their transport first)."""
        self._set_state(DeviceState.CLOSED)


async def stop_task(task: asyncio.Task | None) -> None:
    """Cancel a background task and wait for it; whatever it raised on the way out is moot."""
    if task is None:
        return
    task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):
        pass
