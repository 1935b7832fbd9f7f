"""What every frame source shares: the plane's geometry, the newest-frame slot, the lifecycle.

A source pushes frames with :meth:`FrameSourceBase._push`; :meth:`next_frame` hands out the
newest unread one (older unread frames are dropped and counted: a late cycle never gets a
burst of stale frames). :meth:`_lose` makes every waiting and later ``next_frame`` raise;
:meth:`_refuse` faults the device and makes the next ``next_frame`` raise its named error once
(a malformed message: the stream itself goes on).
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from drivers.base import DeviceState, Frame, PlaneSpec
from drivers.errors import DeviceError, DeviceNotConnected
from drivers.lifecycle import LifecycleMixin


class FrameSourceBase(LifecycleMixin):
    """Base of the frame sources of one imaging plane."""

    def __init__(self, plane: PlaneSpec):
        self.name = f"frames:{plane.name}"
        self._plane = plane
        self._spacing = (float(plane.spacing_mm[0]), float(plane.spacing_mm[1]))
        self._i2p = np.asarray(plane.image_to_probe, dtype=float)
        self._i2p.flags.writeable = False
        self._latest: Frame | None = None
        self._event = asyncio.Event()
        self._dropped = 0
        self._seq = 0
        self._lost: str | None = None
        self._error: DeviceError | None = None  # raised by the next next_frame (_refuse)
        self._before_fault: DeviceState | None = None  # the state reset_fault returns to

    @property
    def dropped(self) -> int:
        """Frames dropped because a newer one came before they were read."""
        return self._dropped

    def _frame(self, img: np.ndarray, t_capture: float, seq: int | None = None, truth=None) -> Frame:
        """A Frame of this plane (the image made read-only)."""
        if img.flags.writeable:
            img = np.ascontiguousarray(img)
            img.flags.writeable = False
        if seq is None:
            self._seq += 1
            seq = self._seq
        return Frame(self._plane.name, seq, t_capture, img, self._spacing, self._i2p, time.monotonic(), truth)

    def _push(self, frame: Frame) -> None:
        if self._latest is not None:
            self._dropped += 1
        self._latest = frame
        self._event.set()

    def _lose(self, why: str) -> None:
        self._lost = why
        self._fault(why)
        self._event.set()

    def _refuse(self, error: DeviceError) -> None:
        """A message this source cannot use (``error`` names why): the device faults (its handler
        hears it), the unread frame is dropped, and the next ``next_frame`` raises ``error``."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            self._before_fault = self._state
        self._fault(str(error))
        self._latest = None
        self._error = error
        self._event.set()

    async def reset_fault(self) -> None:
        """After :meth:`_refuse` (the operator acknowledged): the state it had before, if the
        stream is still there (a lost one stays FAULT until it is connected again)."""
        if self._state is DeviceState.FAULT and self._lost is None and self._before_fault is not None:
            self.fault_reason, self._error = None, None
            self._set_state(self._before_fault, why="fault reset")

    async def next_frame(self) -> Frame:
        """The newest unread frame, waiting for one; DeviceNotConnected once the stream is lost."""
        while True:
            if self._lost is not None or self._state in (DeviceState.UNCONFIGURED, DeviceState.CLOSED):
                raise DeviceNotConnected(self.name, self._lost or f"is {self._state.value}")
            if self._error is not None:
                err, self._error = self._error, None
                raise err
            if self._latest is not None:
                f, self._latest = self._latest, None
                self._event.clear()
                return f
            self._event.clear()
            await self._event.wait()

    async def close(self) -> None:
        """Drop the unread frame and wake any waiter: CLOSED."""
        self._latest = None
        await super().close()
        self._event.set()
