"""The V4L2 grabber's capture thread over a stand-in capture (no grabber on this machine): a
frame the plane cannot use is a named device error that faults the source, and an error of the
capture itself loses the stream with its reason; neither ends the thread unseen (issue 14)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from drivers.base import DeviceState
from drivers.errors import DeviceNotConnected, DeviceProtocolError
from drivers.imaging import v4l2
from niuts_daemon.devices import plane_spec
from tests.integration.drivers.test_imaging import plane


class Capture:
    """cv2.VideoCapture as the thread uses it: ``frames`` in turn (the last one repeats), or an error."""

    def __init__(self, frames: list[np.ndarray | BaseException]):
        self.frames = frames
        self.released = False

    def read(self) -> tuple[bool, np.ndarray]:
        time.sleep(0.01)  # a grabber delivers at its frame rate
        item = self.frames.pop(0) if len(self.frames) > 1 else self.frames[0]
        if isinstance(item, BaseException):
            raise item
        return True, item

    def release(self) -> None:
        self.released = True


async def _source(frames: list[np.ndarray | BaseException], **opts: object) -> v4l2.V4l2Source:
    src = v4l2.V4l2Source(plane({"backend": "v4l2", **opts}).source, plane_spec(plane({"backend": "v4l2"}), 0))
    cap = Capture(frames)
    src._open = lambda: cap  # type: ignore[method-assign]
    await src.connect()
    await src.activate()
    return src


GOOD = np.full((300, 400, 3), 90, np.uint8)  # the plane is 400x300 px


@pytest.mark.parametrize(
    ("bad", "opts", "named"),
    [
        (np.full((1080, 1920, 3), 90, np.uint8), {}, "grabbed frame 1920x1080 px .* is configured as 400x300 px"),
        (np.full((200, 300, 3), 90, np.uint8), {"clip_px": [0, 0, 400, 300]}, "clip .* outside the 300x200 capture"),
    ],
    ids=["wrong_size", "clip_outside"],
)
async def test_a_frame_the_plane_cannot_use_faults_the_source_and_the_capture_goes_on(bad, opts, named):
    good = GOOD if not opts else np.full((400, 500, 3), 90, np.uint8)
    src = await _source([bad, good], **opts)
    try:
        with pytest.raises(DeviceProtocolError, match=named):
            await asyncio.wait_for(src.next_frame(), 3.0)
        assert src.state is DeviceState.FAULT
        f = await asyncio.wait_for(src.next_frame(), 3.0)
        assert f.image.shape == (300, 400)
    finally:
        await src.close()


async def test_an_error_of_the_capture_loses_the_stream_with_its_reason():
    src = await _source([GOOD, RuntimeError("VIDIOC_DQBUF: No such device")])
    try:
        with pytest.raises(DeviceNotConnected, match="V4L2 capture thread failed: RuntimeError"):
            for _ in range(10):
                await asyncio.wait_for(src.next_frame(), 3.0)
        assert src.state is DeviceState.FAULT
    finally:
        await src.close()
