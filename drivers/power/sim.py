"""The simulated room's HIFU output unit: level and enable, written and read back."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import structlog

from drivers.base import DeviceState, PowerSpec
from drivers.errors import DeviceError
from drivers.lifecycle import LifecycleMixin
from drivers.power.config import SimPowerBackend
from drivers.registry import DeviceContext

log = structlog.get_logger("power")


class SimPowerOutput(LifecycleMixin):
    """Every write is a request the room answers with its new output (the read-back)."""

    def __init__(self, cfg: SimPowerBackend, spec: PowerSpec, ctx: DeviceContext):
        self.cfg = cfg
        self.name = "power:sim"
        self._ctx = ctx
        self._timeout = spec.write_timeout_s
        self._room: Any = None
        self._output = (0.0, False)
        self._connects = 0
        self._read_back: tuple[float, bool, float] | None = None  # (level, enable, CLOCK_MONOTONIC)

    @property
    def output(self) -> tuple[float, bool]:
        """The last level and enable the room confirmed."""
        return self._output

    @property
    def link_up(self) -> bool:
        """The room's link: one link for every simulated device (its loss faults this output)."""
        return self._room is None or self._room.connected

    @property
    def connects(self) -> int:
        """Verified connects so far."""
        return self._connects

    @property
    def read_back(self) -> tuple[float, bool, float] | None:
        """What the room's unit last reported (level, enable, time of the reply), or None
        while the link is down (the room gone, or its last request unanswered)."""
        return self._read_back if self._room is not None and self._room.connected else None

    async def connect(self) -> None:
        """Join the simulated room and write the safe state (read back)."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._room = await self._ctx.room()
        self._room.on_lost(self._fault)
        await self._write(0.0, False)
        self._connects += 1
        self._set_state(DeviceState.INACTIVE)

    async def _write(self, level: float, enable: bool) -> None:
        try:
            reply = await self._room.request({"op": "power", "level": level, "enable": enable}, self._timeout)
        except BaseException:
            self._read_back = None  # no answer: what the unit puts out is unknown now
            raise
        back = reply.get("power")
        if isinstance(back, list) and len(back) == 2 and isinstance(back[0], (int, float)):
            self._read_back = (float(back[0]), bool(back[1]), time.monotonic())
        if not (
            isinstance(back, list)
            and len(back) == 2
            and math.isclose(back[0], level, abs_tol=1e-6)
            and back[1] == enable
        ):
            self._fault(f"read-back {back!r} != written {[level, enable]!r}")
            raise DeviceError(self.name, f"read-back {back!r} does not match the written {[level, enable]!r}")
        self._output = (level, enable)

    async def set_output(self, level: float, enable: bool) -> None:
        """Write level and enable; the room's reply is the read-back."""
        if level > 0 or enable:
            self._require(DeviceState.ACTIVE)
        if not (math.isfinite(level) and 0.0 <= level <= 1.0):
            raise DeviceError(self.name, f"level {level!r} outside the calibrated range [0, 1]")
        await self._write(level, enable)

    async def safe_off(self) -> None:
        """Level 0, enable off, while the room is there. Never raises."""
        try:
            if self._room is not None and self._room.connected:
                await asyncio.shield(self._write(0.0, False))
        except Exception as exc:  # the off path never raises; the room's own timeout is the next layer
            log.error("safe_off_failed", device=self.name, error=str(exc))

    async def deactivate(self) -> None:
        """Safe off, then INACTIVE."""
        await self.safe_off()
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)

    async def close(self) -> None:
        """Safe off, then CLOSED."""
        await self.safe_off()
        self._set_state(DeviceState.CLOSED)
