"""The simulated room's HIFU output unit: level and enable, written and read back."""

from __future__ import annotations

import asyncio
import math
import time

import structlog

from drivers.base import DeviceState
from drivers.lifecycle import LifecycleMixin
from niuts_daemon.config import HifuConfig
from niuts_daemon.errors import DeviceError

log = structlog.get_logger("power")


class SimPowerOutput(LifecycleMixin):
    """Every write is a request the room answers with its new output (the read-back)."""

    def __init__(self, *, ctx, hifu: HifuConfig):
        self.name = "power:sim"
        self._ctx = ctx
        self._timeout = hifu.write_timeout_ms / 1000.0
        self._room = None
        self._output = (0.0, False)
        self._read_back: tuple[float, bool, float] | None = None  # (level, enable, CLOCK_MONOTONIC)

    @property
    def output(self) -> tuple[float, bool]:
        return self._output

    @property
    def read_back(self) -> tuple[float, bool, float] | None:
        """What the room's unit last reported (level, enable, time of the reply), or None
        while the link is down (the room gone, or its last request unanswered)."""
        return self._read_back if self._room is not None and self._room.connected else None

    async def connect(self) -> None:
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._room = await self._ctx.room()
        self._room.on_lost(self._fault)
        await self._write(0.0, False)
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
        if level > 0 or enable:
            self._require(DeviceState.ACTIVE)
        if not (math.isfinite(level) and 0.0 <= level <= 1.0):
            raise DeviceError(self.name, f"level {level!r} outside the calibrated range [0, 1]")
        await self._write(level, enable)

    async def safe_off(self) -> None:
        try:
            if self._room is not None and self._room.connected:
                await asyncio.shield(self._write(0.0, False))
        except Exception as exc:  # the off path never raises; the room's own timeout is the next layer
            log.error("safe_off_failed", device=self.name, error=str(exc))

    async def deactivate(self) -> None:
        await self.safe_off()
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)

    async def close(self) -> None:
        await self.safe_off()
        self._set_state(DeviceState.CLOSED)
