"""The trip line: the fastest way to turn the HIFU output off, from any thread.

A Modbus TCP connection of its own to the output unit, on a plain socket (no event loop),
that only ever writes the safe state. The request that turns the amplifier off, its enable
coil off, is encoded once by pymodbus's own PDU and framer classes. A trip patches in a fresh
transaction id and sends it in one non-blocking ``send`` (tens of microseconds), in the
thread that saw the fault:

* the cycle, the moment a plane's frame or its verdict turns power off;
* a CAN listener, the moment it hears an EMCY;
* the watchdog thread, when the cycle falls silent or a heartbeat is overdue.

No trip waits for another thread, for a lock held by slow code, or for an event loop. The
only lock is held for the send itself.

One request is in flight at a time, as simple Modbus TCP servers (pymodbus's among them)
expect: a trip while one is in flight sends nothing more, since that request is itself the
enable-off write or its read-back. The replies are read by one thread only, the owner (the
cycle watchdog's): :meth:`safe_off` trips, checks the reply, writes the level 0, and reads the
level and the enable back. A reply that does not come, or comes wrong (a Modbus exception, a
different value), drops the line. Power is then held off by the interlocks
(``watchdog_not_ready``) until the line is made again.

This needs a connection of its own, so Modbus TCP only. An RTU line has one master: there,
the cycle's verified write is the off path and the module's host watchdog the layer below.
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from dataclasses import dataclass

import structlog
from pymodbus.framer import FramerSocket
from pymodbus.pdu import DecodePDU
from pymodbus.pdu.bit_message import ReadCoilsRequest, WriteSingleCoilRequest
from pymodbus.pdu.register_message import ReadHoldingRegistersRequest, WriteSingleRegisterRequest

from drivers.errors import DeviceError, DeviceNotConnected, DeviceProtocolError, DeviceTimeout
from drivers.power.config import ModbusPowerBackend

log = structlog.get_logger("tripline")


class ReadBackMismatch(DeviceError):
    """The module read back something other than the safe state."""


@dataclass(frozen=True)
class TripLineSettings:
    """Where the trip line connects and what it writes: the output module's address and map."""

    host: str
    port: int
    device_id: int  # Modbus unit id
    enable_coil: int
    level_register: int
    timeout_s: float  # one request's timeout, s

    @classmethod
    def of(cls, out: ModbusPowerBackend) -> TripLineSettings:
        """The trip line to the same module as the main output (Modbus TCP only)."""
        if out.transport != "tcp":
            raise ValueError("a trip line needs Modbus TCP (an RTU line has one master)")
        return cls(out.host, out.port, out.device_id, out.enable_coil, out.level_register, out.timeout_s)


class TripLine:
    """The watchdog's own Modbus TCP connection to the output module, that only writes the safe state.

    Satisfies the ``OffLine`` Protocol the cycle watchdog is typed against: :meth:`trip`
    (any thread), :meth:`connect`, :meth:`safe_off`, :attr:`connected` and :meth:`close`
    (the owner's thread).
    """

    def __init__(self, cfg: TripLineSettings, name: str = "power:tripline", settle_s: float = 0.03):
        self.cfg = cfg
        self.settle_s = (
            settle_s  # how long another master's write in flight may take to land (the cycle's write timeout)
        )
        self.name = f"{name}({cfg.host}:{cfg.port})"
        self._sock: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._framer = FramerSocket(DecodePDU(is_server=False))
        self._tid = 0
        self._inflight: tuple[int, str, int, int] | None = None  # (tid, what, function code, value it must have)
        self._buf = b""
        off = WriteSingleCoilRequest(address=cfg.enable_coil, bits=[False], dev_id=cfg.device_id)
        self._off = bytearray(self._framer.buildFrame(off))
        self.trips = 0  # enable-off requests sent by trip()
        # CLOCK_MONOTONIC of the last enable off this line sent (a trip, a safe off's), and of
        # the last level 0 (a safe off's, its confirmation's): the main output's read-back that
        # finds that part of it after its own write began knows it for our off
        self.t_trip: float | None = None
        self.t_level0: float | None = None

    @property
    def connected(self) -> bool:
        """The line is up (a failed request drops it)."""
        return self._sock is not None

    # -- any thread ---------------------------------------------------------------------
    def trip(self, reason: str = "") -> bool:
        """Send the enable off now, from any thread; never blocks. True when it went out, or
        a request of this line (an enable off or its read-back) is already in flight. False
        when the line is down (the caller's own off path still runs) or the send failed (the
        line is then dropped)."""
        with self._send_lock:
            s = self._sock
            if s is None:
                return False
            if self._inflight is not None:
                return True
            tid = self._next_tid()
            struct.pack_into(">H", self._off, 0, tid)
            if not self._send_locked(s, self._off, f"trip ({reason})"):
                return False
            self._inflight = (tid, "enable off", 5, 0)
            self.trips += 1
            self.t_trip = time.monotonic()
        return True

    def _next_tid(self) -> int:
        self._tid = self._tid % 0xFFFF + 1
        return self._tid

    def _send_locked(self, s: socket.socket, data, what: str) -> bool:
        try:
            sent = s.send(data, socket.MSG_DONTWAIT)
        except OSError as exc:
            sent, why = 0, repr(exc)
        else:
            why = f"sent {sent} of {len(data)} bytes"
        if sent != len(data):
            self._drop_locked(f"{what} not sent: {why}")
            return False
        return True

    # -- the owner's thread -------------------------------------------------------------
    def connect(self) -> None:
        """Connect and write the safe state, confirmed and read back (raises DeviceError)."""
        self.close(write_safe=False)
        c = self.cfg
        try:
            s = socket.create_connection((c.host, c.port), timeout=c.timeout_s * 4)
        except OSError as exc:
            raise DeviceNotConnected(self.name, f"cannot connect: {exc}") from exc
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(False)
        with self._send_lock:
            self._sock, self._buf, self._inflight = s, b"", None
        if not self.safe_off():
            raise DeviceError(self.name, "the safe state could not be written and read back")

    def safe_off(self) -> bool:
        """The enable off (a trip), the level 0, each reply checked, and both read back. Never
        raises; on failure the line is dropped (False).

        A read-back that is not the safe state may be the cycle's own write, in flight on the
        main connection when the trip went out (the fault not yet latched in its loop): the
        safe state is written and read back again, for up to ``settle_s``. Only a module that
        still does not read back safe after that, or a wrong reply to a write, drops the line."""
        c = self.cfg
        t_end = time.monotonic() + self.settle_s
        try:
            while True:
                if not self.trip("safe off"):
                    raise DeviceError(self.name, "not connected")
                self._settle()
                self._request(
                    "level 0",
                    WriteSingleRegisterRequest(address=c.level_register, registers=[0], dev_id=c.device_id),
                    6,
                    level0=True,
                )
                try:
                    self._request(
                        "read back level",
                        ReadHoldingRegistersRequest(address=c.level_register, count=1, dev_id=c.device_id),
                        3,
                    )
                    self._request(
                        "read back enable", ReadCoilsRequest(address=c.enable_coil, count=1, dev_id=c.device_id), 1
                    )
                except ReadBackMismatch as exc:
                    if time.monotonic() < t_end:
                        log.warning("tripline_rewrite", device=self.name, why=str(exc))
                        time.sleep(0.002)
                        continue
                    raise
                return True
        except DeviceError as exc:
            log.error("tripline_failed", device=self.name, error=str(exc))
            self.drop(str(exc))
            return False

    def _request(self, what: str, pdu, fc: int, value: int = 0, level0: bool = False) -> None:
        """One request (after whatever is in flight), and its reply checked; ``level0``: the
        safe off's level 0, booked in :attr:`t_level0` once sent. It can land between the main
        output's level and its enable, after that safe off's enable off went out before the
        main write began (seen at 30 frames/s in the room: a ``power_output`` fault on a
        module that held level 0 with the enable on)."""
        while True:
            self._settle()
            with self._send_lock:
                s = self._sock
                if s is None:
                    raise DeviceError(self.name, "not connected")
                if self._inflight is not None:  # a trip from another thread slipped in
                    continue
                pdu.transaction_id = tid = self._next_tid()
                if not self._send_locked(s, self._framer.buildFrame(pdu), what):
                    raise DeviceError(self.name, f"{what}: not sent")
                if level0:  # only once sent: a booked off that never went out would excuse a lie
                    self.t_level0 = time.monotonic()
                self._inflight = (tid, what, fc, value)
                break
        self._settle()

    def _settle(self) -> None:
        """Wait for the reply of the request in flight, if any, and check it (DeviceError)."""
        t_end = time.monotonic() + self.cfg.timeout_s
        while self._inflight is not None:
            s = self._sock
            if s is None:
                raise DeviceError(self.name, "not connected")
            left = t_end - time.monotonic()
            if left <= 0:
                raise DeviceTimeout(
                    self.name, f"{self._inflight[1]}: no reply within {self.cfg.timeout_s * 1e3:.0f} ms"
                )
            r, _, _ = select.select([s], [], [], left)
            if not r:
                continue
            try:
                chunk = s.recv(4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise DeviceNotConnected(self.name, f"link lost: {exc!r}") from exc
            if not chunk:
                raise DeviceError(self.name, "the module closed the connection")
            self._buf += chunk
            while self._buf and self._inflight is not None:  # bytes it skipped may come before a whole frame
                try:
                    used, pdu = self._framer.handleFrame(self._buf, 0, 0)
                except Exception as exc:  # pymodbus: a frame it cannot decode
                    raise DeviceProtocolError(self.name, f"garbage from the module: {exc}") from exc
                self._buf = self._buf[used:]
                if pdu is not None:
                    self._check(pdu)
                elif not used:
                    break  # a partial frame: read more

    def _check(self, pdu) -> None:
        with self._send_lock:
            due, self._inflight = self._inflight, None
        if due is None:  # the reader only decodes while a request is in flight
            raise DeviceProtocolError(self.name, "a reply with no request in flight")
        tid, what, fc, value = due
        if pdu.transaction_id != tid:
            raise DeviceError(self.name, f"{what}: a reply to transaction {pdu.transaction_id}, not {tid}")
        if pdu.isError():
            raise DeviceError(self.name, f"{what}: Modbus exception {getattr(pdu, 'exception_code', '?')}")
        if pdu.function_code != fc:
            raise DeviceError(self.name, f"{what}: a reply of function {pdu.function_code}, not {fc}")
        try:  # an empty read-back is a device error, not an exception that ends the watchdog thread
            got = int(bool(pdu.bits[0])) if fc in (1, 5) else int(pdu.registers[0])
        except (IndexError, AttributeError, TypeError, ValueError):
            raise DeviceError(self.name, f"{what}: a reply with no value") from None
        if got != value:
            raise (ReadBackMismatch if fc in (1, 3) else DeviceError)(
                self.name, f"{what}: the module has {got}, not {value}"
            )

    def drop(self, why: str) -> None:
        """Close the line, logging why; the next :meth:`connect` makes it again."""
        with self._send_lock:
            self._drop_locked(why)

    def _drop_locked(self, why: str) -> None:
        s, self._sock = self._sock, None
        self._inflight, self._buf = None, b""
        if s is not None:
            log.error("tripline_dropped", device=self.name, why=why)
            s.close()

    def close(self, write_safe: bool = True) -> None:
        """Write the safe state (confirmed), then close."""
        if write_safe and self._sock is not None:
            self.safe_off()
        with self._send_lock:
            s, self._sock = self._sock, None
            self._inflight, self._buf = None, b""
        if s is not None:
            s.close()
