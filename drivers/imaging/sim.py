"""Frames of one plane from the simulated room (see :mod:`simroom.room`)."""

from __future__ import annotations

from drivers.base import DeviceState, Frame, PlaneSpec
from drivers.errors import FrameError
from drivers.imaging.config import SimFramesBackend
from drivers.imaging.source import FrameSourceBase
from drivers.registry import DeviceContext


class SimFrameSource(FrameSourceBase):
    """One imaging plane of the simulated room. Keeps only the newest unread frame."""

    def __init__(self, cfg: SimFramesBackend, spec: PlaneSpec, ctx: DeviceContext):
        super().__init__(spec)
        self.cfg = cfg
        self._ctx = ctx
        self._index = spec.index

    async def connect(self) -> None:
        """Join the simulated room and subscribe to this plane's frames."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        room = await self._ctx.room()
        room.subscribe_frames(self._index, self._on_frame)
        room.on_lost(self._lose)
        self._lost = None
        self._set_state(DeviceState.INACTIVE)

    def _on_frame(self, msg, t_received: float) -> None:
        self._push(self._frame(msg.image, msg.t_capture, seq=msg.seq, truth=msg.truth_mm))

    async def next_frame(self) -> Frame:
        """The newest frame, checked against the configured size."""
        f = await super().next_frame()
        if f.image.shape != (self._plane.height_px, self._plane.width_px):
            raise FrameError(
                self._plane.name,
                f"size {f.image.shape[::-1]} != configured {(self._plane.width_px, self._plane.height_px)}",
                f.seq,
                kind="frame_size_change",
            )
        return f
