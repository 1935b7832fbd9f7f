"""A malformed reply to the trip line is a named device error that drops the line, never an
exception that kills the watchdog thread (an empty read-back raised IndexError)."""

from __future__ import annotations

import asyncio
import struct

import pytest

from drivers.power.tripline import TripLine, TripLineSettings
from niuts_daemon.config import ModbusPowerBackend
from niuts_daemon.errors import DeviceError


def test_an_empty_read_back_is_a_named_device_error():
    async def scenario():
        async def handle(reader, writer):
            while True:
                try:
                    req = await reader.readexactly(12)
                except asyncio.IncompleteReadError:
                    return
                fc = req[7]
                if fc in (5, 6):
                    writer.write(req)  # the writes are echoed, as a module does
                else:  # a read answered with no value at all: byte count 0
                    writer.write(req[:4] + struct.pack(">HBBB", 3, req[6], fc, 0))
                await writer.drain()

        from structlog.testing import capture_logs

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        line = TripLine(
            TripLineSettings.of(ModbusPowerBackend(host="127.0.0.1", port=server.sockets[0].getsockname()[1]))
        )
        try:
            with capture_logs() as logs, pytest.raises(DeviceError, match="safe state could not be written"):
                await asyncio.to_thread(line.connect)
            assert not line.connected
        finally:
            server.close()
            await server.wait_closed()
        return logs

    logs = asyncio.run(scenario())
    failed = [e for e in logs if e["event"] == "tripline_failed"]
    assert failed and ("no value" in failed[0]["error"] or "garbage" in failed[0]["error"]), failed
