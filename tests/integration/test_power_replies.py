"""A malformed reply to the main HIFU output (drivers.power.modbus) is a named device error that
faults the output, as for the trip line (test_tripline_replies.py): a read answered with no value
(byte count 0) raised IndexError out of ``set_output``, past the cycle's DeviceError handler, and
ended the cycle task. Fault injection at the transport: a proxy in front of the simulated module
answers the reads with no value once told to."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest

from drivers.base import DeviceState
from drivers.errors import DeviceProtocolError
from drivers.power.modbus import ModbusPowerOutput
from niuts_daemon.config import ModbusPowerBackend
from simroom.devices.modbus_module import OutputModule, SimModbusModule

READS = {1, 2, 3, 4}  # read coils, discrete inputs, holding registers, input registers


class Proxy:
    """Where the proxy listens, and whether it answers reads with no value."""

    def __init__(self) -> None:
        self.port = 0
        self.empty_reads = False


@asynccontextmanager
async def proxy(upstream: int) -> AsyncIterator[Proxy]:
    """Modbus TCP frames passed through to ``upstream``; reads answered empty while told to."""
    p = Proxy()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        ur, uw = await asyncio.open_connection("127.0.0.1", upstream)
        try:
            while True:
                mbap = await reader.readexactly(7)  # transaction, protocol, length, unit
                pdu = await reader.readexactly(struct.unpack(">H", mbap[4:6])[0] - 1)
                if p.empty_reads and pdu[0] in READS:
                    writer.write(mbap[:4] + struct.pack(">HBBB", 3, mbap[6], pdu[0], 0))  # byte count 0
                else:
                    uw.write(mbap + pdu)
                    await uw.drain()
                    rh = await ur.readexactly(7)
                    writer.write(rh + await ur.readexactly(struct.unpack(">H", rh[4:6])[0] - 1))
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            uw.close()
            writer.close()

    srv = await asyncio.start_server(handle, "127.0.0.1", 0)
    p.port = srv.sockets[0].getsockname()[1]
    try:
        yield p
    finally:
        srv.close()
        await srv.wait_closed()


@pytest.mark.parametrize("level", [0.5, 0.0], ids=["on", "off"])
async def test_a_read_back_with_no_value_is_a_named_error_that_faults_the_output(level: float):
    sim = await SimModbusModule(OutputModule()).start()
    try:
        async with proxy(sim.port) as p:
            out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=p.port, timeout_s=0.2))
            await out.connect()
            try:
                await out.activate()
                await out.set_output(0.5, True)
                assert sim.module.powered
                p.empty_reads = True
                with pytest.raises(DeviceProtocolError, match=r"read back level: the reply carries no value"):
                    await out.set_output(level, level > 0)
                assert out.state is DeviceState.FAULT and "carries no value" in (out.fault_reason or "")
                assert out.read_back is None  # what the module puts out is unknown now
                p.empty_reads = False
                await out.safe_off()
                assert not sim.module.powered
            finally:
                await out.close()
    finally:
        await sim.stop()


async def test_a_read_with_no_value_at_start_up_is_a_named_error_and_nothing_stays_open():
    sim = await SimModbusModule(OutputModule()).start()
    try:
        async with proxy(sim.port) as p:
            p.empty_reads = True
            out = ModbusPowerOutput(ModbusPowerBackend(host="127.0.0.1", port=p.port, timeout_s=0.2))
            with pytest.raises(DeviceProtocolError, match="read back level: the reply carries no value"):
                await out.connect()  # the safe state is written first, and read back
            assert out.state is DeviceState.UNCONFIGURED and out.client is None
            await out.close()
    finally:
        await sim.stop()
