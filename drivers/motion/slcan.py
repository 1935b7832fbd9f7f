"""An slcan USB-CAN adapter (a CANable, a Lawicel CANUSB) read the way its driver should be.

python-can's ``slcanBus`` reads the adapter's serial port a byte a call, and while the port is
quiet it wakes every millisecond (its port timeout) to see whether the caller's timeout ran
out. The CAN listener (python-can's notifier, blocked in ``recv`` for a second at a time) is
then a thread that wants the interpreter lock a thousand times a second and some twenty-five
more times per CAN frame: measured in the simulated room at 30 frames/s, two drives'
heartbeats at 10 ms and their TPDOs, it used 15 % of a core and took the lock from the control
cycle in every millisecond of its frame.

:class:`BulkSlcanBus` is the same adapter protocol (python-can's encoder, parser, open/close
and bit-rate commands, unchanged) with one method replaced: a reply is read with whatever the
port holds in one call, and a quiet port is waited on in ``poll`` for the caller's whole
timeout. Lines are ended by CR (a frame, an OK) or BEL (the adapter's error), as in
python-can. Ports without a file descriptor (pyserial's ``loop://`` and other URL handlers)
are read as python-can reads them, in the port's own timeout.
"""

from __future__ import annotations

import select
import time

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus


class BulkSlcanBus(slcanBus):
    """python-can's slcan interface, reading the port in bulk and blocking while it is quiet."""

    def __init__(self, channel, *args, **kwargs):
        self._poll: select.poll | None = None  # set after the port is open (slcanBus.__init__ writes to it first)
        super().__init__(channel, *args, **kwargs)
        try:
            fd = int(self.serialPortOrig.fileno())
        except (AttributeError, OSError, ValueError, TypeError, NotImplementedError):
            # pyserial's URL handlers (loop://, socket://, ...) have no descriptor, or raise
            # io.UnsupportedOperation: no poll; _read then waits in the port's own timeout, as
            # python-can does (tested with loop://)
            return
        self._poll = select.poll()  # poll, not select: any descriptor number (select stops at 1024)
        self._poll.register(fd, select.POLLIN | select.POLLPRI)

    def _take_line(self) -> str | None:
        """The first complete line in the buffer, with its terminator (None: none yet)."""
        buf = self._buffer
        ends = [i for i in (buf.find(b"\r"), buf.find(b"\a")) if i >= 0]
        if not ends:
            return None
        n = min(ends) + 1
        line = bytes(buf[:n]).decode(errors="replace")
        del buf[:n]
        return line

    def _read(self, timeout: float | None) -> str | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        port = self.serialPortOrig
        with error_check("Could not read from serial device"):
            while True:
                line = self._take_line()
                if line is not None:
                    return line
                waiting = port.in_waiting
                if waiting:
                    got = port.read(waiting)
                    if got:
                        self._buffer.extend(got)
                        continue
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                if self._poll is None:  # no descriptor to wait on: the port's own (short) timeout
                    byte = port.read(1)
                    if byte:
                        self._buffer.extend(byte)
                    continue
                if not self._poll.poll(-1 if left is None else max(1, round(left * 1000))):
                    return None
                got = port.read(max(1, port.in_waiting))
                if not got:  # readable with nothing to read: the other end hung up
                    raise OSError(f"{port.port}: the adapter's port closed")
                self._buffer.extend(got)


__all__ = ["BulkSlcanBus"]
