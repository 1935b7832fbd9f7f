"""The RS-232 axis (J1, the beam rotation): a servo drive speaking Applied Motion's SCL
(Serial Command Language, "Host Command Reference" 920-0002), through pyserial.

Why SCL: it is the documented, widely used ASCII protocol of Applied Motion's STM/SV/STAC
drives, the class of integrated servo/stepper drive that sits on an RS-232 port; every
command has a defined reply, so each one can be awaited and checked. It has no checksum
(RS-232 point to point), so every reply is checked strictly against the form its command
allows, and anything else is a fault.

Framing: a command is 2 letters plus an optional parameter, ended by CR; the reply ends in CR:
``%`` (executed), ``*`` (buffered), ``?N`` (refused, code N), or ``XX=value`` for a query.
Used: ``RV`` (revision: is an SCL drive there), ``EG`` (steps per revolution), ``VE``/``AC``/
``DE`` (speed and ramps), ``AR`` (alarm reset), ``ME``/``MD`` (enable/disable), ``DI`` + ``FP``
(absolute move to a step position), ``SK`` (stop, kill the buffer), ``IE`` (position, signed
steps), ``SC`` (status code), ``AL`` (alarm code).

The serial port is non-blocking on the event loop (``add_reader``); one command is in flight
at a time and every reply is awaited with ``reply_timeout_ms``. A poll task reads position and
status every ``poll_ms`` and sends the newest setpoint as a move when it changed. Silence, a
malformed or truncated reply, a late reply, a refused command, a drive fault or alarm: the axis
faults, with the reason.
"""

from __future__ import annotations

import asyncio
import re
import time

import serial
import structlog

from drivers.base import AxisSpec, DeviceState
from drivers.errors import DeviceError, DeviceProtocolError, DeviceTimeout
from drivers.lifecycle import stop_task
from drivers.motion.axis import AxisBase
from drivers.motion.config import SclAxisBackend

log = structlog.get_logger("scl")

# status code (SC) bits, host command reference: enabled, drive fault, in position, moving, alarm
SC_ENABLED, SC_FAULT, SC_IN_POSITION, SC_MOVING, SC_ALARM = 0x0001, 0x0004, 0x0008, 0x0010, 0x0200
_INT = re.compile(r"^-?\d{1,10}$")
_HEX4 = re.compile(r"^[0-9A-F]{4}$")


class SclError(DeviceProtocolError):
    """The drive refused a command or answered wrongly (silence is a :class:`DeviceTimeout`)."""


class SerialLine:
    """CR-terminated request/reply over a pyserial port on the event loop."""

    def __init__(self, name: str, port: str, baudrate: int, timeout_s: float):
        self.name = name
        self.timeout_s = timeout_s
        try:
            self.ser = serial.serial_for_url(port, baudrate=baudrate, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(name, f"cannot open serial port {port}: {exc}") from exc
        self._buf = bytearray()
        self._waiter: asyncio.Future | None = None
        self._lock = asyncio.Lock()
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self.ser.fileno(), self._readable)

    def _readable(self) -> None:
        try:
            self._buf += self.ser.read(self.ser.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            if self._waiter is not None and not self._waiter.done():
                self._waiter.set_exception(DeviceError(self.name, f"serial read failed: {exc}"))
            return
        while b"\r" in self._buf:
            line, _, rest = bytes(self._buf).partition(b"\r")
            self._buf = bytearray(rest)
            if self._waiter is not None and not self._waiter.done():
                self._waiter.set_result(line)
            # a reply nobody waits for (after a timeout) is dropped

    async def request(self, cmd: str) -> str:
        """Send one command and return its reply line (DeviceTimeout when none comes in time)."""
        async with self._lock:
            self._buf.clear()
            self._waiter = self._loop.create_future()
            try:
                self.ser.write(cmd.encode("ascii") + b"\r")
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(self.name, f"serial write of {cmd!r} failed: {exc}") from exc
            try:
                async with asyncio.timeout(self.timeout_s):
                    line = await self._waiter
            except TimeoutError as exc:
                partial = bytes(self._buf)
                what = f" (got {partial!r} without CR)" if partial else ""
                raise DeviceTimeout(
                    self.name, f"no reply to {cmd!r} within {self.timeout_s * 1e3:.0f} ms{what}"
                ) from exc
            finally:
                self._waiter = None
        try:
            return line.decode("ascii")
        except UnicodeDecodeError as exc:
            raise SclError(self.name, f"reply {line!r} to {cmd!r} is not ASCII") from exc

    def close(self) -> None:
        """Stop reading and close the port."""
        try:
            self._loop.remove_reader(self.ser.fileno())
        except (ValueError, OSError):
            pass
        self.ser.close()


class SclAxis(AxisBase):
    """One joint on an SCL drive over RS-232."""

    def __init__(self, cfg: SclAxisBackend, spec: AxisSpec, ctx: object = None):
        self.cfg = cfg
        self.spec = spec
        self.joint = spec.joint
        self.name = f"axis:{spec.joint}(scl {cfg.port})"
        self.k = cfg.steps_per_unit
        self.max_age = spec.max_status_age_s
        self.line: SerialLine | None = None
        self.position: float | None = None
        self.status: int | None = None
        self.t_status: float | None = None
        self._setpoint: int | None = None
        self._sent: int | None = None
        self._poll: asyncio.Task | None = None

    def _line(self) -> SerialLine:
        """The open serial line; DeviceError when the port is not open (before connect, after close)."""
        if self.line is None:
            raise DeviceError(self.name, "not connected")
        return self.line

    def _last_state(self) -> tuple[float, float]:
        """The last polled position (joint units) and its time (monotonic s); :meth:`connect` reads
        one, so only a call before it finds none (DeviceError)."""
        if self.position is None or self.t_status is None:
            raise DeviceError(self.name, "no position read from the drive yet")
        return self.position, self.t_status

    async def _expect(self, cmd: str, ok: tuple[str, ...] = ("%", "*")) -> str:
        reply = await self._line().request(cmd)
        if reply in ok:
            return reply
        if reply.startswith("?"):
            raise SclError(self.name, f"drive refused {cmd!r} ({reply})")
        raise SclError(self.name, f"reply {reply!r} to {cmd!r} is not one of {', '.join(ok)}")

    async def _query(self, cmd: str, form: re.Pattern) -> str:
        reply = await self._line().request(cmd)
        head = f"{cmd}="
        if reply.startswith("?"):
            raise SclError(self.name, f"drive refused {cmd!r} ({reply})")
        if not reply.startswith(head) or not form.match(reply[len(head) :]):
            raise SclError(
                self.name, f"reply {reply!r} to {cmd!r} is not {head}<{'integer' if form is _INT else 'hex word'}>"
            )
        return reply[len(head) :]

    async def _read_state(self) -> None:
        pos = int(await self._query("IE", _INT))
        sc = int(await self._query("SC", _HEX4), 16)
        self.position, self.status, self.t_status = pos / self.k, sc, time.monotonic()
        if sc & (SC_FAULT | SC_ALARM):
            al = await self._query("AL", _HEX4)
            raise SclError(self.name, f"drive fault: status 0x{sc:04X}, alarm code 0x{al}")
        if self._state is DeviceState.ACTIVE and not sc & SC_ENABLED:
            raise SclError(self.name, f"drive disabled itself (status 0x{sc:04X})")

    async def connect(self) -> None:
        """Open the port, check an SCL drive answers, set its gearing, speed and ramps (disabled)."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        c = self.cfg
        self.line = SerialLine(self.name, c.port, c.baudrate, c.reply_timeout_ms / 1000.0)
        try:
            await self._query("RV", _INT)
            await self._expect("MD")
            await self._expect(f"EG{c.steps_per_rev}")
            await self._expect(f"VE{self.spec.max_speed * self.k / c.steps_per_rev:.4f}")
            acc = c.max_accel * self.k / c.steps_per_rev
            await self._expect(f"AC{acc:.3f}")
            await self._expect(f"DE{acc:.3f}")
            await self._read_state()
        except BaseException:
            self.line.close()
            self.line = None
            raise
        self._poll = asyncio.create_task(self._poll_loop(), name=f"poll {self.name}")
        self._set_state(DeviceState.INACTIVE, position=round(self._last_state()[0], 4))

    async def _poll_loop(self) -> None:
        period = self.cfg.poll_ms / 1000.0
        try:
            while True:
                if self._state is DeviceState.ACTIVE and self._setpoint is not None and self._setpoint != self._sent:
                    target = self._setpoint
                    await self._expect(f"DI{target}")
                    await self._expect("FP")
                    self._sent = target
                await self._read_state()
                await asyncio.sleep(period)
        except DeviceError as exc:
            self._fault(str(exc))
            try:  # best effort: stop the axis (it may be the line that failed)
                await self._line().request("MD")
            except DeviceError:
                pass

    async def activate(self) -> None:
        """Enable the motor holding its present position."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        if self._state is DeviceState.ACTIVE:
            return
        self._sent = self._setpoint = int(round(self._last_state()[0] * self.k))
        await self._expect("ME")
        await self._expect(f"DI{self._sent}")
        self._set_state(DeviceState.ACTIVE)

    def command(self, setpoint: float) -> None:
        """The newest setpoint; the poll task sends it as a move when it changed."""
        self._require(DeviceState.ACTIVE)
        self._guard(setpoint)
        self._setpoint = int(round(setpoint * self.k))

    def actual(self) -> tuple[float, float]:
        """The last polled position and its time."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE, DeviceState.FAULT)
        return self._last_state()

    @property
    def healthy(self) -> tuple[bool, str]:
        """Faulted, or no position reply within ``max_status_age``: not healthy."""
        if self._state is DeviceState.FAULT:
            return False, self.fault_reason or "fault"
        if self.t_status is None or time.monotonic() - self.t_status > self.max_age:
            return False, "no position reply from the drive (stale)"
        return True, ""

    async def reset_fault(self) -> None:
        """The operator's acknowledgement: alarm reset; the axis comes back INACTIVE, disabled."""
        if self.line is None:
            raise DeviceError(self.name, "not connected")
        await stop_task(self._poll)
        await self._expect("AR")
        await self._expect("MD")
        await self._read_state()
        self.fault_reason = None
        self._set_state(DeviceState.INACTIVE)
        self._poll = asyncio.create_task(self._poll_loop(), name=f"poll {self.name}")

    async def deactivate(self) -> None:
        """Stop (kill the buffer) and disable the motor."""
        if self._state is not DeviceState.ACTIVE:
            return
        self._set_state(DeviceState.INACTIVE)
        await self._expect("SK")
        await self._expect("MD")

    async def close(self) -> None:
        """Stop polling, disable the motor if enabled, close the port."""
        await stop_task(self._poll)
        self._poll = None
        if self.line is not None:
            if self._state is DeviceState.ACTIVE:
                try:
                    await self.deactivate()
                except DeviceError:
                    pass
            self.line.close()
            self.line = None
        self._set_state(DeviceState.CLOSED)
