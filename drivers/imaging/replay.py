"""Replay of a recording as a live frame source, paced at its own timestamps or as fast as read."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import NoReturn

import numpy as np

from drivers.base import DeviceState, Frame, PlaneSpec
from drivers.errors import DeviceNotConnected, FrameError
from drivers.imaging.config import ReplayFramesBackend
from drivers.imaging.recording import Recording, open_recording
from drivers.imaging.source import FrameSourceBase
from drivers.lifecycle import stop_task


async def _forever() -> NoReturn:
    """Wait until cancelled."""
    await asyncio.Event().wait()  # nobody else holds this event: it is never set
    raise AssertionError("unreachable")


class ReplaySource(FrameSourceBase):
    """Frames of a recording. ``pace="timestamps"`` plays in real time (times ``speed``);
    ``pace="fast"`` hands out the next frame whenever one is asked for. At the end it loops
    or, without ``loop``, stops sending (the cycle then sees stale frames, as for a dead
    grabber)."""

    def __init__(self, cfg: ReplayFramesBackend, spec: PlaneSpec, ctx: object = None):
        super().__init__(spec)
        self._opts = cfg
        self._rec: Recording | None = None
        self._it: Iterator[tuple[int, float, np.ndarray]] | None = None
        self._task: asyncio.Task | None = None
        self._pace_error: FrameError | None = None  # raised by the next next_frame

    async def connect(self) -> None:
        """Open the recording."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._rec = open_recording(self._opts.path, fps=self._opts.fps, plane=self._opts.plane or self._plane.name)
        self._it = self._rec.frames()
        self._set_state(
            DeviceState.INACTIVE, recording=str(self._rec.path), kind=self._rec.kind, frames=self._rec.length
        )

    def _next_raw(self) -> tuple[float, np.ndarray] | None:
        if self._rec is None or self._it is None:
            raise DeviceNotConnected(self.name, "the recording is not open")
        try:
            _, t, img = next(self._it)
        except StopIteration:
            if not self._opts.loop:
                return None
            self._it = self._rec.frames()
            _, t, img = next(self._it)
        if img.shape != (self._plane.height_px, self._plane.width_px):
            raise FrameError(
                str(self._rec.path),
                f"frame size {img.shape[1]}x{img.shape[0]} != configured "
                f"{self._plane.width_px}x{self._plane.height_px}",
                self._seq,
                kind="frame_size_change",
            )
        return t, img

    async def _pace(self) -> None:
        t_wall0 = None
        t_rec0 = 0.0
        while True:
            try:
                item = self._next_raw()
            except FrameError as exc:
                self._pace_error = exc
                self._event.set()
                return
            if item is None:
                return
            t_rec, img = item
            if t_wall0 is None or t_rec < t_rec0:  # start, or the loop wrapped around
                t_wall0, t_rec0 = time.monotonic(), t_rec
            delay = t_wall0 + (t_rec - t_rec0) / self._opts.speed - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            self._push(self._frame(img, time.monotonic()))

    async def activate(self) -> None:
        """Start pacing (``pace = "timestamps"``)."""
        await super().activate()
        if self._opts.pace == "timestamps" and self._task is None:
            self._task = asyncio.create_task(self._pace(), name=f"replay-{self._plane.name}")

    async def next_frame(self) -> Frame:
        """The next frame: the newest paced one, or (``pace = "fast"``) the next one read."""
        if self._state is not DeviceState.ACTIVE:
            raise DeviceNotConnected(self.name, f"is {self._state.value}")
        if self._opts.pace == "fast":
            item = self._next_raw()
            if item is None:
                await _forever()  # the recording is over: no more frames, ever
            return self._frame(item[1], time.monotonic())
        while True:
            if self._pace_error is not None:
                err, self._pace_error = self._pace_error, None
                raise err
            if self._latest is not None:
                return await super().next_frame()
            self._event.clear()
            await self._event.wait()

    async def deactivate(self) -> None:
        """Stop pacing."""
        await self._stop_task()
        await super().deactivate()

    async def _stop_task(self) -> None:
        await stop_task(self._task)
        self._task = None

    async def close(self) -> None:
        """Stop pacing: CLOSED."""
        await self._stop_task()
        await super().close()
