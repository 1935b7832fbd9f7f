"""The slcan adapter's bulk reader: the same frames as python-can's, without the byte-a-call
reads and the millisecond polling of a quiet port."""

from __future__ import annotations

import os
import threading
import time

import pytest

from drivers.motion.slcan import BulkSlcanBus


@pytest.fixture
def adapter():
    """A pty standing in for the adapter: the bus on its slave end, the test writing the
    adapter's side on the master end (what the bus writes there is drained and kept)."""
    master, slave = os.openpty()
    bus = BulkSlcanBus(channel=os.ttyname(slave), sleep_after_open=0)
    sent = bytearray()
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            try:
                sent.extend(os.read(master, 4096))
            except OSError:
                return

    t = threading.Thread(target=drain, name="test-slcan-drain", daemon=True)
    t.start()
    try:
        yield bus, master, sent
    finally:
        stop.set()
        bus.shutdown()
        os.close(master)
        os.close(slave)
        t.join(2)


def test_frames_in_one_write_and_split_across_writes_arrive_whole_and_in_order(adapter):
    bus, master, sent = adapter
    os.write(master, b"t1232AABB\rt7021" + b"05\rt18")
    m1, m2 = bus.recv(1.0), bus.recv(1.0)
    assert (m1.arbitration_id, bytes(m1.data)) == (0x123, b"\xaa\xbb")
    assert (m2.arbitration_id, bytes(m2.data)) == (0x702, b"\x05")

    def rest() -> None:
        time.sleep(0.05)
        os.write(master, b"381122334455667788\r")

    threading.Thread(target=rest, name="test-slcan-rest", daemon=True).start()
    m3 = bus.recv(2.0)
    assert m3.arbitration_id == 0x183 and bytes(m3.data) == bytes.fromhex("1122334455667788")
    assert b"O\r" in sent  # the adapter was opened with python-can's own command


def test_an_error_bell_is_a_line_of_its_own_and_the_next_frame_still_arrives(adapter):
    bus, master, _ = adapter
    os.write(master, b"\at0811FF\r")
    got = [bus.recv(1.0) for _ in range(2)]
    frames = [m for m in got if m is not None]
    assert len(frames) == 1 and frames[0].arbitration_id == 0x081 and bytes(frames[0].data) == b"\xff"


def test_a_quiet_port_is_waited_on_not_polled(adapter):
    """python-can's slcanBus reads a quiet port every millisecond of its port timeout (about
    300 reads in 0.3 s); this one waits in select and reads nothing until there is something."""
    bus, master, _ = adapter
    port = bus.serialPortOrig
    calls = []
    real = port.read

    def counted(n=1):
        calls.append(n)
        return real(n)

    port.read = counted
    t0 = time.monotonic()
    assert bus.recv(0.3) is None
    assert time.monotonic() - t0 >= 0.29  # it waited the whole timeout
    assert len(calls) == 0
    os.write(master, b"t0000\r")
    m = bus.recv(1.0)
    assert m is not None and m.arbitration_id == 0x000
    assert len(calls) <= 2  # the frame in one read (two if the pty delivered it in two parts)


def test_a_port_without_a_descriptor_is_read_in_its_own_timeout():
    """pyserial's URL handlers (here loop://, which echoes what the bus writes) have no file
    descriptor to wait on: the bus reads them as python-can does, and the frames still come."""
    bus = BulkSlcanBus(channel="loop://", sleep_after_open=0)
    try:
        assert bus._poll is None
        bus.serialPortOrig.write(b"t1232AABB\r")
        got = None
        for _ in range(10):  # the echoed open and bit-rate commands come first, as lines that are no frame
            got = bus.recv(0.2)
            if got is not None:
                break
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\xaa\xbb"
    finally:
        bus.shutdown()
