"""OpenIGTLink IMAGE client (PlusServer, scanners' research interfaces).

The protocol is pyigtl's (``MessageBase.parse_header``, ``ImageMessage.unpack``); the
transport is an asyncio stream, not pyigtl's client thread (a pure-Python thread that polls
every 10 ms: it would hold the daemon's GIL). Only IMAGE messages from the configured device
name are used; others are skipped. When the server goes away the source keeps reconnecting,
with a backoff (10 ms, doubling up to ``reconnect_s``, back to 10 ms after a frame), and logs
the loss and the recovery: a server that accepts and closes at once (a cable pulled on the
scanner's side) is tried a few times a second, not 1,600 times on the real-time loop.
"""

from __future__ import annotations

import asyncio
import time

import cv2
import numpy as np
import pyigtl
import structlog

from drivers.base import DeviceState, PlaneSpec
from drivers.errors import DeviceNotConnected, DeviceProtocolError
from drivers.imaging.config import IgtlFramesBackend
from drivers.imaging.source import FrameSourceBase
from drivers.lifecycle import stop_task

log = structlog.get_logger("igtl")

HEADER = pyigtl.MessageBase.IGTL_HEADER_SIZE
MAX_BODY = 64 * 1024 * 1024


#: the first reconnect after a loss; each failed one doubles it, up to ``reconnect_s``
BACKOFF_MIN_S = 0.01


def image_to_grey(img: np.ndarray) -> np.ndarray:
    """A 2-D uint8 image from an IMAGE message's (k, j, i[, c]) array."""
    if img.ndim == 4:
        img = img[0]
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY) if img.shape[-1] == 3 else img[..., 0]
    elif img.ndim == 3:
        img = img[0]
    if img.dtype != np.uint8:
        lo, hi = float(img.min()), float(img.max())
        img = np.zeros(img.shape, np.uint8) if hi <= lo else ((img - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    return np.ascontiguousarray(img)


async def read_image(reader: asyncio.StreamReader, device: str | None, with_time: bool = False):
    """Read messages until an IMAGE (of ``device``, when given) arrives; return (name, image)
    (and the message's own timestamp, with ``with_time``)."""
    while True:
        header = await reader.readexactly(HEADER)
        try:
            fields = pyigtl.MessageBase.parse_header(header)
        except (UnicodeDecodeError, ValueError) as exc:
            raise DeviceProtocolError("igtl", f"bad OpenIGTLink header: {exc}") from exc
        size = fields["body_size"]
        if size > MAX_BODY:
            raise DeviceProtocolError("igtl", f"message body of {size} bytes is beyond {MAX_BODY}")
        body = await reader.readexactly(size)
        if fields["message_type"] != "IMAGE" or (device and fields["device_name"] != device):
            continue
        msg = pyigtl.ImageMessage()
        try:
            msg.unpack(fields, body)
        except Exception as exc:  # pyigtl raises struct.error, ValueError, and its own error for sub-volume images
            raise DeviceProtocolError("igtl", f"bad IMAGE message from {fields['device_name']!r}: {exc!r}") from exc
        if with_time:
            return fields["device_name"], image_to_grey(msg.image), float(fields["timestamp"])
        return fields["device_name"], image_to_grey(msg.image)


class IgtlSource(FrameSourceBase):
    """IMAGE messages from one OpenIGTLink server = one imaging plane."""

    def __init__(self, cfg: IgtlFramesBackend, spec: PlaneSpec, ctx: object = None):
        super().__init__(spec)
        self._o = cfg
        self._task: asyncio.Task | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._clock_warned = False

    async def _open(self):
        where = f"{self._o.host}:{self._o.port}"
        try:
            async with asyncio.timeout(self._o.connect_timeout_s):
                return await asyncio.open_connection(self._o.host, self._o.port)
        except (OSError, TimeoutError) as exc:
            raise DeviceNotConnected(
                self.name, f"cannot connect to OpenIGTLink server {where}: {exc or 'timeout'}"
            ) from exc

    async def connect(self) -> None:
        """Connect to the server (DeviceNotConnected when it is not there) and start reading."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        reader, self._writer = await self._open()
        self._task = asyncio.create_task(self._run(reader), name=f"igtl-{self._plane.name}")
        self._set_state(DeviceState.INACTIVE, server=f"{self._o.host}:{self._o.port}")

    async def _run(self, reader: asyncio.StreamReader | None) -> None:
        lost = False
        backoff = BACKOFF_MIN_S
        self.reconnects = 0
        while True:
            if reader is None:
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, self._o.reconnect_s)  # until a frame comes through
                self.reconnects += 1
                try:
                    reader, self._writer = await self._open()
                except DeviceNotConnected:
                    continue
                log.warning("igtl_recovered", plane=self._plane.name)
                lost = False
            try:
                _, img, t_sent = await read_image(reader, self._o.device_name, with_time=True)
            except (asyncio.IncompleteReadError, ConnectionError, OSError, DeviceProtocolError) as exc:
                if not lost:
                    log.error("igtl_lost", plane=self._plane.name, error=str(exc) or type(exc).__name__)
                    lost = True
                self._close_writer()
                reader = None
                continue
            backoff = BACKOFF_MIN_S
            now = time.monotonic()
            if self._o.clock == "sender":
                # the sender stamps the acquisition with this host's CLOCK_MONOTONIC (the same
                # machine, or a synchronised clock): trust it only when it is plausible
                if not (now - 1.0 <= t_sent <= now + 0.001):
                    if not self._clock_warned:
                        log.error(
                            "igtl_bad_timestamp",
                            plane=self._plane.name,
                            sent=t_sent,
                            now=now,
                            then="arrival time minus latency_ms",
                        )
                        self._clock_warned = True
                    t_cap = now - self._o.latency_ms / 1000.0
                else:
                    t_cap = t_sent
            else:
                t_cap = now - self._o.latency_ms / 1000.0
            self._push(self._frame(img, t_cap))

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    async def close(self) -> None:
        """Stop reading and close the connection: CLOSED."""
        await stop_task(self._task)
        self._task = None
        self._close_writer()
        await super().close()
