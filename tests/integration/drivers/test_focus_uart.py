"""The focus-data UART driver against its simulated HIFU driver on a pty."""

from __future__ import annotations

import asyncio

import pytest

from drivers.focus import protocol as P
from drivers.focus.uart import UartFocusDriver
from niuts_daemon.config import UartFocusBackend
from niuts_daemon.errors import DeviceError
from simroom.devices.focus_uart import SimFocusUart


@pytest.fixture
def sim():
    s = SimFocusUart(range_mm=5.0).start()
    yield s
    s.close()


def _driver(path: str) -> UartFocusDriver:
    return UartFocusDriver(UartFocusBackend(port=path, reply_timeout_ms=50.0))


def test_frames_round_trip_and_a_corrupt_one_is_refused():
    f = P.encode(P.SET_FOCUS, P.offsets_payload((1.25, -0.5, 3.0)))
    d = P.Decoder()
    [(cmd, payload)] = d.feed(b"\x00\xffjunk" + f)
    assert cmd == P.SET_FOCUS and P.offsets(payload) == pytest.approx((1.25, -0.5, 3.0)) and d.skipped == 6
    bad = bytearray(f)
    bad[4] ^= 0x01
    with pytest.raises(P.ProtocolError, match="CRC"):
        P.Decoder().feed(bytes(bad))
    assert P.Decoder().feed(f[:5]) == []  # a partial frame waits for the rest


async def test_sets_the_focus_and_reads_it_back(sim):
    drv = _driver(sim.path)
    await drv.connect()
    try:
        await drv.activate()
        await drv.set_focus((1.0, -2.5, 0.75))
        assert sim.offset == pytest.approx((1.0, -2.5, 0.75)) and drv.offset == pytest.approx((1.0, -2.5, 0.75))
        with pytest.raises(DeviceError, match="steering range"):
            await drv.set_focus((6.0, 0.0, 0.0))  # refused before it is sent
        sim.range_mm = 0.5  # the HIFU driver itself refuses: NAK
        with pytest.raises(DeviceError, match="out of the steering range"):
            await drv.set_focus((1.0, 0.0, 0.0))
        assert drv.state.value == "fault"
    finally:
        await drv.close()


@pytest.mark.parametrize(
    "mode, reason",
    [("silent", "no reply"), ("garbage", "no reply|bad reply"), ("bad_crc", "bad reply"), ("slow", "no reply")],
)
async def test_each_fault_knob_is_a_fault_with_its_reason(sim, mode, reason):
    drv = _driver(sim.path)
    await drv.connect()
    await drv.activate()
    sim.mode = mode
    with pytest.raises(DeviceError) as err:
        await drv.set_focus((0.5, 0.0, 0.0))
    assert any(r in str(err.value) for r in reason.split("|")), str(err.value)
    assert drv.state.value == "fault"
    sim.mode = "ok"
    await asyncio.sleep(0.35)
    await drv.close()


async def _connected_with_poll(sim) -> tuple[UartFocusDriver, list]:
    drv = UartFocusDriver(UartFocusBackend(port=sim.path, reply_timeout_ms=50.0, poll_ms=20.0))
    faults = []
    drv.set_fault_handler(lambda dev, why: faults.append(why))
    await drv.connect()
    await drv.activate()
    return drv, faults


async def test_the_link_is_polled_and_silence_faults_it(sim):
    drv, faults = await _connected_with_poll(sim)
    try:
        await asyncio.sleep(0.2)
        assert drv.polls >= 3 and drv.state.value == "active"  # polled, and answered
        sim.mode = "silent"
        await asyncio.sleep(0.3)
        assert drv.state.value == "fault" and faults and "liveness" in faults[0] and "no reply" in faults[0]
        sim.mode = "ok"
        await drv.reset_fault()  # acknowledge brings it back
        assert drv.state.value == "active"
    finally:
        await drv.close()


async def test_a_garbled_reply_to_the_poll_faults_the_link(sim):
    drv, faults = await _connected_with_poll(sim)
    try:
        sim.mode = "garbage"
        await asyncio.sleep(0.3)
        assert drv.state.value == "fault" and faults
    finally:
        await drv.close()


async def test_a_port_that_goes_away_faults_the_link_and_its_reader_is_removed(sim):
    drv, faults = await _connected_with_poll(sim)
    fd = drv.ser.fileno()
    try:
        sim.close()  # the USB-UART unplugged: the other end of the pty is gone
        await asyncio.sleep(0.3)
        assert drv.state.value == "fault" and faults
        loop = asyncio.get_running_loop()
        assert not loop.remove_reader(fd)  # no reader left on the dead port (no busy loop)
    finally:
        await drv.close()
