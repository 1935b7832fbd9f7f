"""In-memory fakes of the device Protocols (``drivers.base``), for unit tests of the layers
above: the cycle, the operator's commands, the cycle watchdog. No transport, no thread, no
room process (as httpx's ``MockTransport`` is to its transports).

* :class:`FakeFrameSource`: frames the test pushes (or an error to raise); keeps only the
  newest unread one, as the real sources do, and counts the dropped ones.
* :class:`FakeAxis`: follows its setpoint at once (or at ``speed`` units/s), reports its
  position with the time; can fault, or fail its reads, on demand.
* :class:`FakePowerOutput`: records every write and safe off; can fail (or hang) its writes.
* :class:`FakeFocus`: records the focus offsets.
* :class:`FakeOffLine`: the cycle watchdog's own off line (``safety.off_line.OffLine``):
  records trips and safe offs; its safe off can fail, which drops it.

Every fake keeps the lifecycle of ``drivers.base``: commands that move or energise need
ACTIVE, and are refused with a :class:`DeviceError` that names the device otherwise.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.base import DeviceState, Frame
from drivers.errors import DeviceError, DeviceNotConnected


class FakeDevice:
    """The lifecycle every fake shares: connect -> INACTIVE, activate -> ACTIVE, ``fault``."""

    def __init__(self, name: str):
        self.name = name
        self._state = DeviceState.UNCONFIGURED
        self.fault_reason: str | None = None
        self.on_fault: Callable[[FakeDevice, str], None] | None = None

    @property
    def state(self) -> DeviceState:
        """Where the device is in its lifecycle."""
        return self._state

    async def connect(self) -> None:
        """Connected and readable: INACTIVE (a faulted device comes back clean)."""
        self._state, self.fault_reason = DeviceState.INACTIVE, None

    async def activate(self) -> None:
        """INACTIVE -> ACTIVE (refused in any other state)."""
        self.require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        self._state = DeviceState.ACTIVE

    async def deactivate(self) -> None:
        """ACTIVE -> INACTIVE."""
        if self._state is DeviceState.ACTIVE:
            self._state = DeviceState.INACTIVE

    async def close(self) -> None:
        """CLOSED; safe to call in any state, any number of times."""
        self._state = DeviceState.CLOSED

    async def reset_fault(self) -> None:
        """A faulted device back to INACTIVE (as a drive's fault reset)."""
        if self._state is DeviceState.FAULT:
            self._state, self.fault_reason = DeviceState.INACTIVE, None

    def fault(self, reason: str) -> None:
        """Fault now (tells ``on_fault``, as the real drivers do)."""
        if self._state not in (DeviceState.FAULT, DeviceState.CLOSED):
            self._state, self.fault_reason = DeviceState.FAULT, reason
            if self.on_fault is not None:
                self.on_fault(self, reason)

    def set_fault_handler(self, handler: Callable[[FakeDevice, str], None] | None) -> None:
        """Have ``handler(device, reason)`` called the moment the device faults."""
        self.on_fault = handler

    def require(self, *states: DeviceState) -> None:
        """Raise a DeviceError naming the device and its state unless it is in one of ``states``."""
        if self._state not in states:
            if self._state in (DeviceState.UNCONFIGURED, DeviceState.CLOSED):
                raise DeviceNotConnected(self.name, f"is {self._state.value}")
            why = f": {self.fault_reason}" if self._state is DeviceState.FAULT else ""
            raise DeviceError(self.name, f"is {self._state.value}{why}, needs {'/'.join(s.value for s in states)}")


class FakeFrameSource(FakeDevice):
    """One plane's frames, pushed by the test; ``next_frame`` waits for one."""

    def __init__(
        self, name: str, spacing_mm: tuple[float, float] = (0.3, 0.3), image_to_probe: np.ndarray | None = None
    ):
        super().__init__(name)
        self.spacing_mm = spacing_mm
        self.image_to_probe = np.eye(4) if image_to_probe is None else image_to_probe
        self._next: Frame | BaseException | None = None
        self._arrived = asyncio.Event()
        self._seq = 0
        self._dropped = 0

    def push(self, image: np.ndarray, t_capture: float | None = None, truth_mm=None) -> Frame:
        """A new frame of ``image`` captured at ``t_capture`` (now by default); an unread one is dropped."""
        self._seq += 1
        img = np.asarray(image, dtype=np.uint8)
        img.flags.writeable = False
        t = time.monotonic() if t_capture is None else t_capture
        f = Frame(self.name, self._seq, t, img, self.spacing_mm, self.image_to_probe, time.monotonic(), truth_mm)
        self._put(f)
        return f

    def push_error(self, exc: BaseException) -> None:
        """``next_frame`` raises ``exc`` (a FrameError, DeviceNotConnected) instead of a frame."""
        self._put(exc)

    def _put(self, item: Frame | BaseException) -> None:
        if isinstance(self._next, Frame):
            self._dropped += 1
        self._next = item
        self._arrived.set()

    async def next_frame(self) -> Frame:
        """The newest frame not yet returned; waits for one."""
        while self._next is None:
            self._arrived.clear()
            await self._arrived.wait()
        item, self._next = self._next, None
        if isinstance(item, BaseException):
            raise item
        return item

    @property
    def dropped(self) -> int:
        """Frames replaced by a newer one before they were read."""
        return self._dropped


class FakeAxis(FakeDevice):
    """A joint that follows its setpoint: at once, or at ``speed`` (units/s) on ``clock``."""

    def __init__(
        self,
        name: str,
        position: float = 0.0,
        speed: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        super().__init__(name)
        self.setpoint = self._pos = float(position)
        self.speed = speed
        self.clock = clock
        self._t = clock()
        self.commands: list[float] = []
        self.read_error: str | None = None  # actual() raises DeviceError with this while set
        self.read_delay_s = 0.0  # actual() blocks this long (a slow stage, for deadline tests)

    def command(self, setpoint: float) -> None:
        """A position setpoint (ACTIVE only; a non-finite one is refused)."""
        self.require(DeviceState.ACTIVE)
        if not math.isfinite(setpoint):
            raise DeviceError(self.name, f"setpoint {setpoint!r} is not finite")
        self._advance()
        self.setpoint = float(setpoint)
        self.commands.append(self.setpoint)
        if self.speed is None:
            self._pos = self.setpoint

    def _advance(self) -> None:
        now = self.clock()
        if self.speed is not None:
            step = self.speed * max(0.0, now - self._t)
            self._pos += max(-step, min(step, self.setpoint - self._pos))
        self._t = now

    def set_fast_off(self, off: Callable[[str], None] | None) -> None:
        """The fake has no listener thread of its own: nothing calls ``off``."""
        self.fast_off = off

    def heartbeat_overdue(self, now: float) -> str | None:
        """A fake drive has no heartbeat: never overdue."""
        return None

    def set_late_policy(self, policy: Callable[[str, str], bool] | None) -> None:
        """Kept for tests to call, as a driver calls it for a late reply (the fake is never late)."""
        self.late_policy = policy

    doubt = ""  # a test sets it: the axis in doubt (a tolerated late reply)

    @property
    def in_doubt(self) -> str:
        """What a test set in :attr:`doubt`."""
        return self.doubt

    def actual(self) -> tuple[float, float]:
        """(position, the time it was reported: now)."""
        if self.read_delay_s:
            time.sleep(self.read_delay_s)
        if self.read_error is not None:
            raise DeviceError(self.name, self.read_error)
        self._advance()
        return self._pos, self._t

    @property
    def healthy(self) -> tuple[bool, str]:
        """(False, why) while faulted."""
        if self._state is DeviceState.FAULT:
            return False, self.fault_reason or "fault"
        return True, ""


class FakePowerOutput(FakeDevice):
    """The HIFU output: every write recorded as (level, enable); fails or hangs on demand."""

    def __init__(self, name: str = "power:fake"):
        super().__init__(name)
        self._output = (0.0, False)
        self.writes: list[tuple[float, bool]] = []
        self.safe_offs = 0
        self.fail_writes: str | None = None  # set_output raises DeviceError with this while set
        self.write_delay_s = 0.0  # set_output awaits this long before it writes (a hung module)
        self._read_back: tuple[float, bool, float] | None = None  # (level, enable, time) as last written
        self.connects = 0

    @property
    def link_up(self) -> bool:
        """The fake's link is up unless it faulted."""
        return self._state is not DeviceState.FAULT

    @property
    def read_back(self) -> tuple[float, bool, float] | None:
        """The last write as the device reports it, with its time; None while the link is down."""
        return self._read_back if self.link_up else None

    async def connect(self) -> None:
        """Connected (counted, as the real outputs count verified connects)."""
        await super().connect()
        self.connects += 1

    @property
    def output(self) -> tuple[float, bool]:
        """The last level and enable written."""
        return self._output

    @property
    def powered(self) -> bool:
        """Power is on now (level above zero and enable on)."""
        return self._output[0] > 0 and self._output[1]

    async def set_output(self, level: float, enable: bool) -> None:
        """Write level and enable (power needs ACTIVE; the level must be in [0, 1])."""
        if level > 0 or enable:
            self.require(DeviceState.ACTIVE)
        if not (math.isfinite(level) and 0.0 <= level <= 1.0):
            raise DeviceError(self.name, f"level {level!r} outside the calibrated range [0, 1]")
        if self.write_delay_s:
            await asyncio.sleep(self.write_delay_s)
        if self.fail_writes is not None:
            self.fault(self.fail_writes)
            raise DeviceError(self.name, self.fail_writes)
        self._output = (float(level), bool(enable))
        self._read_back = (*self._output, time.monotonic())
        self.writes.append(self._output)

    async def safe_off(self) -> None:
        """Level 0, enable off; never raises (even while writes fail)."""
        self.safe_offs += 1
        self._output = (0.0, False)
        self._read_back = (0.0, False, time.monotonic())
        self.writes.append(self._output)

    async def close(self) -> None:
        """Safe off, then CLOSED."""
        await self.safe_off()
        await super().close()


class FakeFocus(FakeDevice):
    """The HIFU driver's focus steering: the offsets it was sent."""

    def __init__(self, name: str = "focus:fake"):
        super().__init__(name)
        self.offsets: list[tuple[float, float, float]] = []

    async def set_focus(self, offset_mm: tuple[float, float, float]) -> None:
        """Steer the focus (ACTIVE only)."""
        self.require(DeviceState.ACTIVE)
        self.offsets.append(tuple(float(x) for x in offset_mm))  # type: ignore[arg-type]


class FakeOffLine:
    """The cycle watchdog's own off line, in memory: trips and safe offs recorded with their time."""

    def __init__(self, output: FakePowerOutput | None = None):
        self.output = output  # when given, an off here turns that output off too (one module, two links)
        self._connected = False
        self.connects = 0
        self.trips: list[tuple[float, str]] = []  # (CLOCK_MONOTONIC, reason)
        self.safe_offs: list[float] = []
        self.fail_safe_off = False  # safe_off fails (and drops the line) while set
        self.fail_connect: str | None = None  # connect raises DeviceError with this while set
        self.closed = False
        self._lock = threading.Lock()

    @property
    def connected(self) -> bool:
        """True while the line is up."""
        return self._connected

    def connect(self) -> None:
        """Up, and the safe state written (raises DeviceError while ``fail_connect`` is set)."""
        if self.fail_connect is not None:
            raise DeviceError("offline:fake", self.fail_connect)
        self._connected = True
        self.connects += 1
        if not self.safe_off():
            raise DeviceError("offline:fake", "the safe state could not be written")

    def trip(self, reason: str = "") -> bool:
        """The enable off, now; False while the line is down."""
        with self._lock:
            if not self._connected:
                return False
            self.trips.append((time.monotonic(), reason))
            self._off()
            return True

    def safe_off(self) -> bool:
        """The whole safe state; False (and the line dropped) while ``fail_safe_off`` is set."""
        with self._lock:
            if not self._connected or self.fail_safe_off:
                self._connected = False
                return False
            self.safe_offs.append(time.monotonic())
            self._off()
            return True

    def _off(self) -> None:
        if self.output is not None:
            self.output._output = (0.0, False)

    def close(self) -> None:
        """Down; safe to call more than once."""
        self._connected = False
        self.closed = True
