"""The OpenIGTLink source against a server that sends one malformed message among good images
(issue 14, "malformed replies anywhere"): each is a named device error that faults the source
and is raised by ``next_frame`` (so the cycle latches it), never a reader task that died unseen
while the stream went quiet. An unusable image in a sound stream is skipped and the stream goes
on; one that broke the framing drops the connection, which is made again."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import numpy as np
import pyigtl
import pytest

import drivers.imaging.igtl as igtl
from drivers.base import DeviceState
from drivers.errors import DeviceNotConnected, DeviceProtocolError
from drivers.imaging.igtl import IgtlSource
from niuts_daemon.devices import plane_spec
from tests.integration.drivers.test_imaging import plane

W, H = 400, 300  # the plane's configured size (test_imaging.plane)
GOOD = np.random.default_rng(1).integers(20, 230, size=(1, H, W), dtype=np.uint8)


def image(a: np.ndarray) -> bytes:
    """An IMAGE message of these pixels, as pyigtl packs it."""
    return pyigtl.ImageMessage(a, device_name="Image").pack()


def with_body_size(msg: bytes, size: int) -> bytes:
    """``msg`` with the header's body size replaced (an absurd one: the body is not there)."""
    off = 2 + 12 + 20 + 8  # version, type, device name, timestamp
    return msg[:off] + struct.pack(">Q", size) + msg[off + 8 :]


class Server:
    """The test's OpenIGTLink server: its port and the connections made to it."""

    def __init__(self) -> None:
        self.port = 0
        self.connections = 0


@asynccontextmanager
async def server(first: bytes) -> AsyncIterator[Server]:
    """A server that sends ``first`` on its first connection, then good images at 50 Hz on
    every connection."""
    st = Server()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        st.connections += 1
        try:
            if st.connections == 1:
                writer.write(first)
            while True:
                writer.write(image(GOOD))
                await writer.drain()
                await asyncio.sleep(0.02)
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()

    srv = await asyncio.start_server(serve, "127.0.0.1", 0)
    st.port = srv.sockets[0].getsockname()[1]
    try:
        yield st
    finally:
        srv.close()
        await srv.wait_closed()


async def _source(port: int) -> tuple[IgtlSource, list[str]]:
    p = plane({"backend": "igtl", "port": port, "reconnect_s": 0.05})
    src = IgtlSource(p.source, plane_spec(p, 0))
    heard: list[str] = []
    src.set_fault_handler(lambda dev, why: heard.append(why))
    await src.connect()
    await src.activate()
    return src, heard


@pytest.mark.parametrize(
    ("first", "named", "reconnects"),
    [
        (image(GOOD[:, :48, :64]), "IMAGE from 'Image': 64x48 px, but plane 'p' is configured as 400x300 px", False),
        (image(np.repeat(GOOD, 3, axis=0)), "a volume of 3 slices, not one 2-D image", False),
        (image(np.zeros((1, H, W, 0), np.uint8)), "0 components per pixel", False),
        (image(np.zeros((1, H, W, 2), np.uint8)), "2 components per pixel", False),
        (image(np.full((1, H, W), np.nan, np.float32)), "pixel values that are not finite", False),
        (with_body_size(image(GOOD), 1 << 30), r"IMAGE from 'Image' with a body of 1073741824 bytes, beyond", True),
        (image(GOOD)[:58] + b"\x00" * 10 + image(GOOD)[68:], "bad IMAGE message from 'Image'", True),
    ],
    ids=["wrong_size", "volume", "no_components", "two_components", "nan", "absurd_body", "garbled_body"],
)
async def test_a_malformed_image_is_a_named_device_error_that_faults_the_source(
    first: bytes, named: str, reconnects: bool
):
    async with server(first) as srv:
        src, heard = await _source(srv.port)
        try:
            with pytest.raises(DeviceProtocolError, match=named) as err:
                await asyncio.wait_for(src.next_frame(), 3.0)
            assert str(err.value).startswith("frames:p: ")  # the device is named
            assert src.state is DeviceState.FAULT and src.fault_reason == str(err.value)
            assert heard == [str(err.value)], "the fault handler (the service's off path) heard it"
            f = await asyncio.wait_for(src.next_frame(), 3.0)  # the stream goes on: good images come
            assert f.image.shape == (H, W)
            assert (srv.connections > 1) is reconnects, srv.connections  # only a broken framing reconnects
            await src.reset_fault()  # the operator acknowledged: the source is itself again
            assert src.state is DeviceState.ACTIVE and src.fault_reason is None
        finally:
            await src.close()


async def test_an_unexpected_error_in_the_reader_loses_the_stream_with_its_reason(monkeypatch):
    def broken(*_a: object) -> np.ndarray:
        raise ZeroDivisionError("a bug in the conversion")

    monkeypatch.setattr(igtl, "grey_image", broken)
    async with server(b"") as srv:
        src, heard = await _source(srv.port)
        try:
            with pytest.raises(DeviceNotConnected, match="OpenIGTLink reader failed: ZeroDivisionError"):
                await asyncio.wait_for(src.next_frame(), 3.0)
            assert src.state is DeviceState.FAULT and heard
        finally:
            await src.close()
