"""The focus data to the HIFU driver over a USB-UART (pyserial, non-blocking on the event loop):
the framed protocol of :mod:`drivers.focus.protocol`. Every command's reply is awaited with a
timeout and checked (the focus reply is the read-back of the applied offset); a NAK, a bad
frame, garbage, silence or a late reply faults the driver with the reason.

**The link is alive, or the driver is faulted.** From connect on, a PING is sent every
``poll_ms`` whenever no other command is in flight; silence for two polls, a short or garbled
reply, or a closed port (a USB-UART unplugged) faults the driver, and the service turns power off
(``on_fault``). A read error removes the port's reader (a dead fd stays readable: no busy loop)."""

from __future__ import annotations

import asyncio
import math

import serial

from drivers.base import DeviceState, FocusSpec
from drivers.errors import DeviceError, DeviceNotConnected, DeviceTimeout
from drivers.focus import protocol as P
from drivers.focus.config import UartFocusBackend
from drivers.lifecycle import LifecycleMixin


class UartFocusDriver(LifecycleMixin):
    """The :class:`~drivers.base.FocusDriver` on the HIFU driver's focus UART."""

    def __init__(self, cfg: UartFocusBackend, spec: FocusSpec | None = None, ctx: object = None):
        self.cfg = cfg
        self.name = f"focus:uart({self.cfg.port})"
        self.ser: serial.SerialBase | None = None
        self._dec = P.Decoder()
        self._waiter: asyncio.Future | None = None
        self._lock = asyncio.Lock()
        self.offset = (0.0, 0.0, 0.0)
        self._poll: asyncio.Task | None = None
        self.polls = 0

    def _open_port(self) -> serial.SerialBase:
        """The port; the reader and the requests only run between connect's open and close."""
        if self.ser is None:
            raise DeviceNotConnected(self.name, "serial port is not open")
        return self.ser

    def _readable(self) -> None:
        try:
            ser = self._open_port()
            data = ser.read(ser.in_waiting or 1)
            if not data:
                raise OSError("end of file (the port is gone)")
        except (serial.SerialException, OSError) as exc:
            why = f"serial read failed: {exc}"
            self._drop_reader()  # a dead port stays readable: no busy loop on the event loop
            self._complete(exc=DeviceError(self.name, why))
            if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
                self._fault(why)
            return
        try:
            frames = self._dec.feed(data)
        except P.ProtocolError as exc:
            self._complete(exc=DeviceError(self.name, f"bad reply: {exc}"))
            return
        for f in frames:
            self._complete(frame=f)

    def _complete(self, frame=None, exc=None) -> None:
        if self._waiter is not None and not self._waiter.done():
            if exc is not None:
                self._waiter.set_exception(exc)
            else:
                self._waiter.set_result(frame)

    async def _request(self, cmd: int, payload: bytes = b"") -> tuple[int, bytes]:
        async with self._lock:
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                self._open_port().write(P.encode(cmd, payload))
                async with asyncio.timeout(self.cfg.reply_timeout_ms / 1000.0):
                    rc, rp = await self._waiter
            except TimeoutError as exc:
                skipped = f" ({self._dec.skipped} stray bytes)" if self._dec.skipped else ""
                raise DeviceTimeout(
                    self.name, f"no reply to command 0x{cmd:02X} within {self.cfg.reply_timeout_ms:g} ms{skipped}"
                ) from exc
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(self.name, f"serial write failed: {exc}") from exc
            finally:
                self._waiter = None
        if rc == P.NAK:
            code = rp[0] if rp else 0
            raise DeviceError(
                self.name, f"HIFU driver refused command 0x{cmd:02X}: {P.NAK_TEXT.get(code, f'code {code}')}"
            )
        return rc, rp

    def _drop_reader(self) -> None:
        if self.ser is not None:
            try:
                asyncio.get_running_loop().remove_reader(self.ser.fileno())
            except (ValueError, OSError, RuntimeError, serial.SerialException):
                pass

    async def _liveness(self) -> None:
        """PING every ``poll_ms`` while the link is up. Silence for two polls in a row (one late
        reply on a loaded machine is not a dead link), or at once a wrong or garbled reply or a
        port error, faults the driver."""
        period = self.cfg.poll_ms / 1000.0
        misses = 0
        while self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            await asyncio.sleep(period)
            if self._lock.locked() or self.ser is None:
                continue  # a command is in flight: its reply is the sign of life
            try:
                rc, rp = await self._request(P.PING)
                if rc != P.PONG or len(rp) != 1:
                    raise DeviceError(self.name, f"reply 0x{rc:02X} {rp.hex()} to the liveness PING is not PONG")
            except DeviceError as exc:
                why = str(exc.args[-1] if exc.args else exc)
                misses += 1
                if "no reply" in why and misses < 2 and self.ser is not None:
                    continue
                if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
                    self._fault(f"liveness: {why}")
                return
            misses = 0
            self.polls += 1

    async def connect(self) -> None:
        """Open the port, PING the driver, steer to the geometric focus (read back); ends INACTIVE."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        try:
            ser = self.ser = serial.serial_for_url(
                self.cfg.port, baudrate=self.cfg.baudrate, timeout=0, write_timeout=0
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(self.name, f"cannot open serial port {self.cfg.port}: {exc}") from exc
        asyncio.get_running_loop().add_reader(ser.fileno(), self._readable)
        try:
            rc, rp = await self._request(P.PING)
            if rc != P.PONG or len(rp) != 1:
                raise DeviceError(self.name, f"reply 0x{rc:02X} {rp.hex()} to PING is not PONG")
            await self._steer((0.0, 0.0, 0.0))
        except BaseException:
            self._close_port()
            raise
        self._set_state(DeviceState.INACTIVE)
        self._poll = asyncio.get_running_loop().create_task(self._liveness(), name=f"{self.name} liveness")

    async def set_focus(self, offset_mm: tuple[float, float, float]) -> None:
        """Steer the focus by ``offset_mm`` (ACTIVE only); the reply is the read-back, checked."""
        self._require(DeviceState.ACTIVE)
        await self._steer(offset_mm)

    async def _steer(self, offset_mm: tuple[float, float, float]) -> None:
        off = tuple(float(v) for v in offset_mm)
        if len(off) != 3 or not all(math.isfinite(v) for v in off):
            raise DeviceError(self.name, f"bad focus offset {offset_mm!r}")
        if any(abs(v) > self.cfg.range_mm for v in off):
            raise DeviceError(self.name, f"focus offset {off} outside the steering range +-{self.cfg.range_mm:g} mm")
        try:
            rc, rp = await self._request(P.SET_FOCUS, P.offsets_payload(off))
            if rc != P.FOCUS:
                raise DeviceError(self.name, f"reply 0x{rc:02X} to SET_FOCUS is not FOCUS")
            back = P.offsets(rp)
            if any(abs(a - b) > P.UNIT_MM / 2 for a, b in zip(back, off, strict=True)):
                raise DeviceError(self.name, f"focus read-back {back} != {off}")
        except DeviceError as exc:
            self._fault(str(exc))
            raise
        self.offset = back

    def _close_port(self) -> None:
        if self.ser is not None:
            self._drop_reader()
            try:
                self.ser.close()
            except (serial.SerialException, OSError):
                pass
            self.ser = None

    async def reset_fault(self) -> None:
        """After an acknowledged fault: the port opened again, PING, the focus centred, and
        active again (the focus link energises nothing by itself)."""
        await self.close()
        self._set_state(DeviceState.UNCONFIGURED, why="reset after a fault")
        self._dec = P.Decoder()
        await self.connect()
        await self.activate()

    async def close(self) -> None:
        """Stop polling and close the port."""
        if self._poll is not None:
            self._poll.cancel()
            try:
                await self._poll
            except (asyncio.CancelledError, Exception):
                pass
            self._poll = None
        self._close_port()
        self._set_state(DeviceState.CLOSED)
