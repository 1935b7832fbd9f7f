"""The simulated room's HIFU focus driver (electronic steering offset)."""

from __future__ import annotations

import math
from typing import Any

from drivers.base import DeviceState, FocusSpec
from drivers.errors import DeviceError
from drivers.focus.config import SimFocusBackend
from drivers.lifecycle import LifecycleMixin
from drivers.registry import DeviceContext


class SimFocusDriver(LifecycleMixin):
    """The :class:`~drivers.base.FocusDriver` of the simulated room: sends the steering offset; the room confirms it."""

    def __init__(self, cfg: SimFocusBackend, spec: FocusSpec, ctx: DeviceContext):
        self.cfg = cfg
        self.name = "focus:sim"
        self._ctx = ctx
        self._room: Any = None

    async def connect(self) -> None:
        """Join the simulated room."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._room = await self._ctx.room()
        self._room.on_lost(self._fault)
        self._set_state(DeviceState.INACTIVE)

    async def set_focus(self, offset_mm: tuple[float, float, float]) -> None:
        """Steer the focus by ``offset_mm``; the room's reply is the read-back."""
        self._require(DeviceState.ACTIVE)
        if len(offset_mm) != 3 or not all(math.isfinite(x) for x in offset_mm):
            raise DeviceError(self.name, f"bad focus offset {offset_mm!r}")
        reply = await self._room.request({"op": "focus", "offset_mm": list(offset_mm)}, timeout=0.1)
        if reply.get("focus") != list(offset_mm):
            raise DeviceError(self.name, f"focus read-back {reply.get('focus')!r} != {list(offset_mm)!r}")
