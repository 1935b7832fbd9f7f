"""Frames of one plane from the simulated room (see :mod:`drivers.simroom`)."""

from __future__ import annotations

import asyncio

import numpy as np

from niuts_daemon.config import PlaneConfig
from niuts_daemon.errors import DeviceNotConnected, FrameError

from ..base import DeviceState, Frame
from ..lifecycle import LifecycleMixin


class SimFrameSource(LifecycleMixin):
    """One imaging plane of the simulated room. Keeps only the newest unread frame."""

    def __init__(self, *, ctx, plane: PlaneConfig, index: int):
        self.name = f"frames:{plane.name}"
        self._ctx = ctx
        self._plane = plane
        self._index = index
        self._spacing = (float(plane.spacing_mm[0]), float(plane.spacing_mm[1]))
        self._i2p = np.asarray(plane.image_to_probe, dtype=float)
        self._i2p.flags.writeable = False
        self._latest: Frame | None = None
        self._event = asyncio.Event()
        self._dropped = 0
        self._lost: str | None = None

    @property
    def dropped(self) -> int:
        return self._dropped

    async def connect(self) -> None:
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        room = await self._ctx.room()
        room.subscribe_frames(self._index, self._on_frame)
        room.on_lost(self._on_lost)
        self._lost = None
        self._set_state(DeviceState.INACTIVE)

    def _on_frame(self, msg, t_received: float) -> None:
        if self._latest is not None:
            self._dropped += 1
        self._latest = Frame(
            source=self._plane.name,
            seq=msg.seq,
            t_capture=msg.t_capture,
            image=msg.image,
            spacing_mm=self._spacing,
            image_to_probe=self._i2p,
            t_received=t_received,
            truth_mm=msg.truth_mm,
        )
        self._event.set()

    def _on_lost(self, why: str) -> None:
        self._lost = why
        self._fault(why)
        self._event.set()

    async def next_frame(self) -> Frame:
        while True:
            if self._lost is not None or self._state in (DeviceState.UNCONFIGURED, DeviceState.CLOSED):
                raise DeviceNotConnected(self.name, self._lost or f"is {self._state.value}")
            if self._latest is not None:
                f, self._latest = self._latest, None
                self._event.clear()
                if f.image.shape != (self._plane.height_px, self._plane.width_px):
                    raise FrameError(self._plane.name, f"size {f.image.shape[::-1]} != configured "
                                     f"{(self._plane.width_px, self._plane.height_px)}", f.seq)
                return f
            self._event.clear()
            await self._event.wait()

    async def activate(self) -> None:
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        self._set_state(DeviceState.ACTIVE)

    async def deactivate(self) -> None:
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)

    async def close(self) -> None:
        self._latest = None
        self._set_state(DeviceState.CLOSED)
        self._event.set()
