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
at a time and every reply is awaited with its own timeout, :func:`reply_timeout_s`: the time the
command and the longest reply it allows take on the line at the configured baud rate, plus
:data:`TURNAROUND_S` (or ``reply_timeout_ms`` where it is set). A poll task reads position and
status with ``poll_ms`` of idle line between two polls and sends the newest setpoint as a move
when it changed. Silence, a malformed or truncated reply, a late reply, a refused command, a
drive fault or alarm: the axis faults, with the reason (:class:`SclError` for a reply of the
wrong form, :class:`~drivers.errors.DeviceTimeout` for silence); so does anything else that
ends the poll task, and a read error of the port removes its reader (no busy loop).

A late reply that the daemon's late policy tolerates (``service.late_tolerance``, counted with
the late cycles and frames: a USB-serial adapter's latency timer, a descheduled host) only
puts the axis in doubt, power off, while the line waits for that reply, checks that its form
fits the command that timed out, and drops it (:meth:`SerialLine.resync`); any request waits
for a pending late reply first, so no reply is taken for another's. A reply that never comes
within the position's age limit is silence, and faults.

The poll's exchanges have exactly these timeouts; the commands outside it (connect, enable,
disable, reset) at least :data:`COMMAND_FLOOR_S`. Timing at 9600 baud (8N1: 10 bits, 1.04 ms a
character): ``IE`` + CR and the longest reply ``IE=-2147483648`` + CR are 18 characters, 18.8
ms, so its timeout is 21.8 ms; ``SC`` (11 characters) 14.5 ms. Silence is seen at most
``poll_ms`` + 21.8 ms after it begins: 23.8 ms with the default 2 ms gap (at 115200 baud, 6.6
ms). Why 2 ms: the gap adds to that time in full, against issue 14's 30 ms, and with 5 ms the
bench's p99 from the fault to power off was 30.4 ms (the cycle's off write comes on top); at
9600 baud a poll (IE and SC, 29 characters, 30 ms of line) then keeps the line busy about 94% of
the time, and a move (DI and FP, up to 25 characters more) stretches one poll, never the timeouts.
"""

from __future__ import annotations

import asyncio
import re
import time
from dataclasses import dataclass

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
_INT = re.compile(r"-?[0-9]{1,10}")
_HEX4 = re.compile(r"[0-9A-F]{4}")
#: 8N1 framing: start bit, 8 data bits, stop bit
BITS_PER_CHAR = 10
#: allowance beyond the bytes' own time on the line: the drive's parsing and answering and the
#: host's scheduling of the reader. An assumption, not a datasheet figure: check it on the real
#: drive (set ``reply_timeout_ms`` where it answers slower)
TURNAROUND_S = 0.003
#: the longest reply of each kind, CR included: an acknowledgement (``%``, ``*``, ``?NN``), a
#: query of a signed 32-bit integer (``XX=-2147483648``), of a hex word (``XX=FFFF``)
REPLY_ACK, REPLY_INT, REPLY_HEX4 = 4, 15, 8
#: the shortest timeout of the commands outside the poll (connect, enable, disable, reset): they
#: are not what watches the drive, and a start-up on a loaded machine must not fail for 20 ms
COMMAND_FLOOR_S = 0.1


def reply_timeout_s(baudrate: int, cmd: str, reply_chars: int) -> float:
    """How long the reply to ``cmd`` may take: ``cmd`` + CR and a reply of ``reply_chars``
    characters on the line at ``baudrate``, plus :data:`TURNAROUND_S`."""
    return (len(cmd) + 1 + reply_chars) * BITS_PER_CHAR / baudrate + TURNAROUND_S


class SclError(DeviceProtocolError):
    """The drive refused a command or answered wrongly (silence is a :class:`DeviceTimeout`)."""


@dataclass(frozen=True, slots=True)
class _LateReply:
    """A request that timed out: its command, whether it is a query, and its reply when it comes."""

    cmd: str
    query: bool
    came: asyncio.Future


class SerialLine:
    """CR-terminated request/reply over a pyserial port on the event loop. ``timeout_s`` fixes
    every reply's timeout; None: each request's own, from the baud rate (:func:`reply_timeout_s`)."""

    def __init__(self, name: str, port: str, baudrate: int, timeout_s: float | None):
        self.name = name
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.read_error: DeviceError | None = None
        try:
            self.ser = serial.serial_for_url(port, baudrate=baudrate, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(name, f"cannot open serial port {port}: {exc}") from exc
        self._buf = bytearray()
        self._waiter: asyncio.Future | None = None
        # a request that timed out, whose reply may still come: the next line is that reply
        self._late: _LateReply | None = None
        self._lock = asyncio.Lock()
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self.ser.fileno(), self._readable)

    def _readable(self) -> None:
        try:
            self._buf += self.ser.read(self.ser.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            # a port that fails once (the adapter unplugged) stays readable: drop the reader, or
            # the loop would call this again at once, for ever
            self.read_error = DeviceError(self.name, f"serial read failed: {exc}")
            self._remove_reader()
            for f in (self._waiter, self._late.came if self._late is not None else None):
                if f is not None and not f.done():
                    f.set_exception(self.read_error)
            return
        while b"\r" in self._buf:
            line, _, rest = bytes(self._buf).partition(b"\r")
            self._buf = bytearray(rest)
            if self._waiter is not None and not self._waiter.done():
                self._waiter.set_result(line)
            elif self._late is not None and not self._late.came.done():  # the late reply: checked, dropped
                self._late.came.set_result(line)
            # any other reply nobody waits for is dropped

    async def request(self, cmd: str, reply_chars: int = REPLY_INT, floor_s: float = 0.0) -> str:
        """Send one command and return its reply line (DeviceTimeout when none comes in time;
        ``reply_chars``: the longest reply it allows, CR included, which sets its timeout, never
        shorter than ``floor_s``)."""
        timeout = self.timeout_s if self.timeout_s is not None else reply_timeout_s(self.baudrate, cmd, reply_chars)
        timeout = max(timeout, floor_s)
        async with self._lock:
            if self.read_error is not None:
                raise self.read_error
            if self._late is not None and not await self._take_late(timeout):
                late, self._late = self._late, None  # given up: the next request goes out
                raise DeviceTimeout(
                    self.name, f"{cmd!r} not sent: the reply to {late.cmd!r} that timed out has not come either"
                )
            self._buf.clear()
            waiter = self._waiter = self._loop.create_future()
            try:
                try:
                    self.ser.write(cmd.encode("ascii") + b"\r")
                except (serial.SerialException, OSError) as exc:
                    raise DeviceError(self.name, f"serial write of {cmd!r} failed: {exc}") from exc
                # asyncio.wait, not asyncio.timeout: a reply the reader took in the same loop turn
                # as the timer (a loop that was late) is a reply, not a silence
                await asyncio.wait({waiter}, timeout=timeout)
            finally:
                self._waiter = None
            if not waiter.done():
                waiter.cancel()
                self._late = _LateReply(cmd, reply_chars != REPLY_ACK, self._loop.create_future())
                partial = bytes(self._buf)
                what = f" (got {partial!r} without CR)" if partial else ""
                raise DeviceTimeout(self.name, f"no reply to {cmd!r} within {timeout * 1e3:.1f} ms{what}")
            line = waiter.result()
        try:
            return line.decode("ascii")
        except UnicodeDecodeError as exc:
            raise SclError(self.name, f"reply {line!r} to {cmd!r} is not ASCII") from exc

    async def resync(self, limit_s: float) -> bool:
        """After a request that timed out: wait up to ``limit_s`` for its late reply and drop
        it, once its form fits that request (a query's ``XX=``, an acknowledgement's ``%``,
        ``*`` or ``?N``; else DeviceProtocolError: the line is out of step). True when it came
        (or none was pending): the next request's reply is its own. False: silence."""
        async with self._lock:
            if self.read_error is not None:
                raise self.read_error
            return self._late is None or await self._take_late(limit_s)

    def forget_late(self) -> None:
        """Stop waiting for a late reply (the axis faulted: its reset starts the line over)."""
        self._late = None

    async def _take_late(self, limit_s: float) -> bool:
        """(Lock held) the pending late reply within ``limit_s``: True, checked and dropped;
        False when it has not come. A reply the reader took in the same loop turn as the timer
        is a reply (asyncio.wait, as in :meth:`request`)."""
        late = self._late
        assert late is not None
        await asyncio.wait({late.came}, timeout=max(limit_s, 0.0))
        if not late.came.done():
            return False
        self._late = None
        line = late.came.result()  # the port's read error, if it failed meanwhile
        text = line.decode("ascii", "replace")
        fits = text.startswith(f"{late.cmd[:2]}=") if late.query else (text in ("%", "*") or text.startswith("?"))
        if not fits:
            raise DeviceProtocolError(
                self.name, f"late reply {line!r} does not fit {late.cmd!r}: the line is out of step"
            )
        return True

    def _remove_reader(self) -> None:
        try:
            self._loop.remove_reader(self.ser.fileno())
        except (ValueError, OSError, serial.SerialException):
            pass

    def close(self) -> None:
        """Stop reading and close the port."""
        self._remove_reader()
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

    async def _expect(self, cmd: str, ok: tuple[str, ...] = ("%", "*"), floor_s: float = COMMAND_FLOOR_S) -> str:
        reply = await self._line().request(cmd, REPLY_ACK, floor_s)
        if reply in ok:
            return reply
        if reply.startswith("?"):
            raise SclError(self.name, f"drive refused {cmd!r} ({reply})")
        raise SclError(self.name, f"reply {reply!r} to {cmd!r} is not one of {', '.join(ok)}")

    async def _query(self, cmd: str, form: re.Pattern, floor_s: float = COMMAND_FLOOR_S) -> str:
        reply = await self._line().request(cmd, REPLY_INT if form is _INT else REPLY_HEX4, floor_s)
        head = f"{cmd}="
        if reply.startswith("?"):
            raise SclError(self.name, f"drive refused {cmd!r} ({reply})")
        if not reply.startswith(head) or not form.fullmatch(reply[len(head) :]):
            raise SclError(
                self.name, f"reply {reply!r} to {cmd!r} is not {head}<{'integer' if form is _INT else 'hex word'}>"
            )
        return reply[len(head) :]

    async def _read_state(self, floor_s: float = COMMAND_FLOOR_S) -> None:
        pos = int(await self._query("IE", _INT, floor_s))
        sc = int(await self._query("SC", _HEX4, floor_s), 16)
        self.position, self.status, self.t_status = pos / self.k, sc, time.monotonic()
        if sc & (SC_FAULT | SC_ALARM):  # a fault whatever the alarm query does (its timeout is no late reply)
            try:
                code = "0x" + await self._query("AL", _HEX4)
            except DeviceError as exc:
                code = f"unread ({exc})"
            raise SclError(self.name, f"drive fault: status 0x{sc:04X}, alarm code {code}")
        if self._state is DeviceState.ACTIVE and not sc & SC_ENABLED:
            raise SclError(self.name, f"drive disabled itself (status 0x{sc:04X})")

    async def connect(self) -> None:
        """Open the port, check an SCL drive answers, set its gearing, speed and ramps (disabled)."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        c = self.cfg
        fixed = c.reply_timeout_ms / 1000.0 if c.reply_timeout_ms is not None else None
        self.line = SerialLine(self.name, c.port, c.baudrate, fixed)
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
                try:
                    if (
                        self._state is DeviceState.ACTIVE
                        and self._setpoint is not None
                        and self._setpoint != self._sent
                    ):
                        target = self._setpoint
                        await self._expect(f"DI{target}", floor_s=0.0)
                        await self._expect("FP", floor_s=0.0)
                        self._sent = target
                    await self._read_state(floor_s=0.0)
                except DeviceTimeout as exc:
                    await self._late_reply(exc)  # tolerated: resynced, poll again (the move is sent again)
                    continue
                self._doubt = ""  # a whole poll answered in time after the late one
                await asyncio.sleep(period)
        except DeviceError as exc:
            self._fault(str(exc))
        except Exception as exc:  # whatever ends the poll faults the axis: never a silent end
            log.error("poll_failed", device=self.name, error=repr(exc))
            self._fault(f"poll task failed: {exc!r}")
        try:  # best effort: stop the axis (it may be the line that failed)
            self._line().forget_late()
            await self._line().request("MD", REPLY_ACK)
        except DeviceError:
            pass

    async def _late_reply(self, exc: DeviceTimeout) -> None:
        """A reply of the poll that did not come in time. Without a late policy, or when the
        policy says this one latches: the axis faults (``exc`` is raised). Tolerated: the axis
        is in doubt (power is off and stays off while it is), the line waits for the late reply
        for as long as the last position may still be used (``max_status_age``), drops it, and
        the poll starts over (a move is sent again: DI/FP are absolute). No reply within that:
        silence, the axis faults."""
        policy = self._late_policy
        if policy is None or not policy("drive_reply_late", str(exc)):
            raise exc
        self._doubt = str(exc)
        age = time.monotonic() - self.t_status if self.t_status is not None else self.max_age
        left = self.max_age - age
        if not await self._line().resync(left):
            raise DeviceTimeout(self.name, f"{exc}; nor later: no reply within {max(left, 0.0) * 1e3:.0f} ms more")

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
