"""OpenIGTLink IMAGE client (PlusServer, scanners' research interfaces).

The protocol is pyigtl's (``MessageBase.parse_header``, ``ImageMessage.unpack``); the
transport is an asyncio stream, not pyigtl's client thread (a pure-Python thread that polls
every 10 ms: it would hold the daemon's GIL). Only IMAGE messages from the configured device
name are used; others are skipped. When the server goes away the source keeps reconnecting,
with a backoff (10 ms, doubling up to ``reconnect_s``, back to 10 ms after a frame), and logs
the loss and the recovery: a server that accepts and closes at once (a cable pulled on the
scanner's side) is tried a few times a second, not 1,600 times on the real-time loop.

**Malformed messages fault the device.** A header that does not parse, a body beyond what the
plane's image can need, an IMAGE that does not unpack, or one of a type or size the plane
cannot use (:mod:`drivers.imaging.igtl_image`) is a named :class:`DeviceProtocolError`: the
source faults (its handler hears it) and the cycle's next ``next_frame`` raises it, so the
cycle latches it. A message that broke the framing drops the connection (reconnected with the
backoff); an unusable image in a sound stream is skipped and the stream goes on. Any other
error ends the reader with the stream lost and its reason (``next_frame`` raises it), never a
reader task that died unseen.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pyigtl
import structlog

from drivers.base import DeviceState, PlaneSpec
from drivers.errors import DeviceNotConnected, DeviceProtocolError
from drivers.imaging.config import IgtlFramesBackend
from drivers.imaging.igtl_image import grey_image, image_to_grey, max_image_body
from drivers.imaging.source import FrameSourceBase
from drivers.lifecycle import stop_task

log = structlog.get_logger("igtl")

HEADER = pyigtl.MessageBase.IGTL_HEADER_SIZE
MAX_BODY = 64 * 1024 * 1024


#: the first reconnect after a loss; each failed one doubles it, up to ``reconnect_s``
BACKOFF_MIN_S = 0.01


class BadImage(DeviceProtocolError):
    """An IMAGE in a sound stream that this plane cannot use (the framing is intact)."""


async def read_message(
    reader: asyncio.StreamReader, device: str | None, max_image: int = MAX_BODY, name: str = "igtl"
) -> tuple[str, np.ndarray, float]:
    """Read messages until an IMAGE (of ``device``, when given) arrives; return (its device
    name, pyigtl's pixel array, the message's timestamp). An IMAGE body beyond ``max_image``
    bytes, any body beyond :data:`MAX_BODY`, a bad header or an IMAGE that does not unpack is
    a DeviceProtocolError of ``name`` (the framing may be lost: drop the connection)."""
    while True:
        header = await reader.readexactly(HEADER)
        try:
            fields = pyigtl.MessageBase.parse_header(header)
        except (UnicodeDecodeError, ValueError) as exc:
            raise DeviceProtocolError(name, f"bad OpenIGTLink header: {exc}") from exc
        size = fields["body_size"]
        ours = fields["message_type"] == "IMAGE" and (not device or fields["device_name"] == device)
        limit = min(max_image, MAX_BODY) if ours else MAX_BODY
        if size > limit:
            what = f"IMAGE from {fields['device_name']!r}" if ours else f"{fields['message_type']!r} message"
            raise DeviceProtocolError(name, f"{what} with a body of {size} bytes, beyond {limit}")
        body = await reader.readexactly(size)
        if not ours:
            continue
        msg = pyigtl.ImageMessage()
        try:
            msg.unpack(fields, body)
        except Exception as exc:  # pyigtl raises struct.error, ValueError, and its own error for sub-volume images
            raise DeviceProtocolError(name, f"bad IMAGE message from {fields['device_name']!r}: {exc!r}") from exc
        return fields["device_name"], np.asarray(msg.image), float(fields["timestamp"])


async def read_image(reader: asyncio.StreamReader, device: str | None, with_time: bool = False):
    """Read messages until an IMAGE (of ``device``, when given) arrives; return (name, image)
    (and the message's own timestamp, with ``with_time``); the image made grey, unchecked."""
    sender, pixels, t = await read_message(reader, device)
    img = image_to_grey(pixels)
    return (sender, img, t) if with_time else (sender, img)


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
        try:
            await self._read(reader)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug or a foreign error: the stream is lost, with why, not a silent end
            log.error("igtl_reader_failed", plane=self._plane.name, error=repr(exc))
            self._lose(f"OpenIGTLink reader failed: {exc!r}")

    async def _read(self, reader: asyncio.StreamReader | None) -> None:
        lost = False
        refused = False  # a malformed message was refused since the last good frame (logged once)
        max_image = max_image_body(self._plane)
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
                sender, pixels, t_sent = await read_message(reader, self._o.device_name, max_image, self.name)
                img = self._grey(pixels, sender)
            except BadImage as exc:  # the stream is sound: skip this image
                refused = self._refused(exc, refused)
                continue
            except DeviceProtocolError as exc:  # the framing may be lost: reconnect (with the backoff)
                refused = self._refused(exc, refused)
                self._close_writer()
                reader = None
                continue
            except (asyncio.IncompleteReadError, ConnectionError, OSError) as exc:
                if not lost:
                    log.error("igtl_lost", plane=self._plane.name, error=str(exc) or type(exc).__name__)
                    lost = True
                self._close_writer()
                reader = None
                continue
            backoff = BACKOFF_MIN_S
            refused = False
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

    def _grey(self, pixels: np.ndarray, sender: str) -> np.ndarray:
        try:
            return grey_image(pixels, self._plane, self.name, sender)
        except DeviceProtocolError as exc:
            raise BadImage(exc.device, str(exc).removeprefix(f"{exc.device}: ")) from exc

    def _refused(self, exc: DeviceProtocolError, logged: bool) -> bool:
        """Fault the source with ``exc`` (next_frame raises it); log it once until a good frame."""
        if not logged:
            log.error("igtl_malformed", plane=self._plane.name, error=str(exc))
        self._refuse(exc)
        return True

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
