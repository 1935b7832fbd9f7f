"""The device interfaces every backend implements, and the frame type.

Lifecycle (after ros2_control's hardware components)::

    UNCONFIGURED --connect()--> INACTIVE --activate()--> ACTIVE
                                   ^  <--deactivate()--   |
    any state --close()--> CLOSED (safe to call again)    |
    a detected failure --> FAULT (readable state kept; activate() refused until reconnect)

INACTIVE means "connected, readable": positions and status can be read, nothing moves or
energises. Only ACTIVE devices may move a joint or put out power. Consumers import these
Protocols, never a backend.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


class DeviceState(enum.Enum):
    """Where a device is in its lifecycle."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class Frame:
    """One image of one plane, as it left the frame source.

    ``image`` is 8-bit grey, read-only. ``t_capture`` is CLOCK_MONOTONIC seconds (the same
    clock in every process of this machine). ``truth_mm`` is the simulator's ground truth of
    the target in the base frame; real sources leave it None and no control stage reads it.
    """

    source: str
    seq: int
    t_capture: float
    image: np.ndarray
    spacing_mm: tuple[float, float]
    image_to_probe: np.ndarray
    t_received: float = 0.0
    truth_mm: tuple[float, float, float] | None = field(default=None, compare=False)


#: called on the event loop with (device, reason) the moment a device faults
FaultHandler = Callable[["Device", str], None]
#: a thread-safe request to turn power off now, with the reason (the cycle watchdog's)
OffRequest = Callable[[str], None]
#: on the event loop, a driver's late reply (kind, detail): True when it only withholds power
#: (the daemon's late tolerance), False when the driver must fault
LatePolicy = Callable[[str, str], bool]


@dataclass(frozen=True)
class AxisSpec:
    """What a motor axis needs from the rest of the configuration: its joint and the cycle."""

    joint: str
    min: float  # the joint's range, mm or deg
    max: float
    max_speed: float  # mm/s or deg/s
    period_s: float  # the control cycle's period (the frame period), s
    max_status_age_s: float  # an actual position older than this is a fault, s
    max_accel: float | None = None  # the acceleration the servo allows itself on this joint (None: no limit)


@dataclass(frozen=True)
class PlaneSpec:
    """What a frame source needs of its imaging plane: name, place among the planes, geometry."""

    name: str
    index: int
    width_px: int
    height_px: int
    spacing_mm: tuple[float, float]  # pixel size (u, v), mm/px
    image_to_probe: tuple[tuple[float, ...], ...]  # 4x4 pose of the image frame in the probe frame


@dataclass(frozen=True)
class PowerSpec:
    """What the power output needs beyond its own model."""

    write_timeout_s: float  # a power write slower than this is a fault, s


@dataclass(frozen=True)
class FocusSpec:
    """What the focus link needs beyond its own model (nothing yet: kept so every backend is built alike)."""


@runtime_checkable
class Device(Protocol):
    """What every device has: a name, a lifecycle state, fault reporting, and idempotent close."""

    name: str

    @property
    def state(self) -> DeviceState:
        """Where the device is in its lifecycle."""

    @property
    def fault_reason(self) -> str | None:
        """Why the device is in FAULT (None when it is not)."""

    def set_fault_handler(self, handler: FaultHandler | None) -> None:
        """Have ``handler(device, reason)`` called (on the event loop) the moment the device faults."""

    async def connect(self) -> None:
        """Open the transport and verify the device; ends INACTIVE."""

    async def activate(self) -> None:
        """Allow motion / output; ends ACTIVE."""

    async def deactivate(self) -> None:
        """Stop motion / output and hold; ends INACTIVE."""

    async def reset_fault(self) -> None:
        """After an acknowledged fault: back to INACTIVE (never moving, never energised) where
        the device has a way to recover; one that has none keeps its state. Raises DeviceError
        when a reset fails."""

    async def close(self) -> None:
        """Release everything. Safe to call in any state, any number of times."""


@runtime_checkable
class FrameSource(Device, Protocol):
    """A stream of frames of one imaging plane."""

    async def next_frame(self) -> Frame:
        """The newest frame not yet returned (older unread ones are dropped and counted).

        Waits for one if none is there; the caller bounds the wait. Raises FrameError for a
        corrupt frame and DeviceNotConnected when the stream is gone.
        """

    @property
    def dropped(self) -> int:
        """Frames dropped because a newer one arrived before they were read."""


@runtime_checkable
class MotorAxis(Device, Protocol):
    """One joint's drive. Commands are non-blocking; status comes from the drive's own reports."""

    def command(self, setpoint: float) -> None:
        """Send a position setpoint (mm or deg). Only in ACTIVE; never blocks the cycle."""

    def actual(self) -> tuple[float, float]:
        """(actual position, CLOCK_MONOTONIC time it was reported)."""

    @property
    def healthy(self) -> tuple[bool, str]:
        """(True, "") when the drive reports no fault, else (False, why)."""

    def set_fast_off(self, off: OffRequest | None) -> None:
        """Have ``off(reason)`` called from the driver's own listener thread the moment it hears
        of a fault, before the event loop sees it (thread-safe: the watchdog's trip line)."""

    def heartbeat_overdue(self, now: float) -> str | None:
        """Thread-safe: why power must go off now because the drive's own heartbeat is overdue,
        or None (always None for a drive without a heartbeat)."""

    def set_late_policy(self, policy: LatePolicy | None) -> None:
        """Have ``policy(kind, detail)`` decide whether a late reply of the drive only withholds
        power (True) or faults the axis (False; also without a policy)."""

    @property
    def in_doubt(self) -> str:
        """Why the axis's reports cannot back power right now, "" when they can (a tolerated
        late reply, until the drive answers in time again)."""


@runtime_checkable
class PowerOutput(Device, Protocol):
    """The HIFU amplifier drive: level (fraction of full scale) and enable."""

    async def set_output(self, level: float, enable: bool) -> None:
        """Write level and enable, read back, raise DeviceError on failure or mismatch."""

    async def safe_off(self) -> None:
        """Level 0 and enable off, by the shortest path the device has. Never raises."""

    @property
    def output(self) -> tuple[float, bool]:
        """The last level and enable confirmed by the device."""

    @property
    def link_up(self) -> bool:
        """The device holds a working connection (False once a failed safe off dropped it,
        until :meth:`reset_fault` makes a new one). One attribute read: safe from any thread."""

    @property
    def connects(self) -> int:
        """Verified connects so far: the cycle watchdog re-makes its own line only after a new one."""

    @property
    def read_back(self) -> tuple[float, bool, float] | None:
        """What the device last reported (level, enable, CLOCK_MONOTONIC time of the read),
        or None while its link is down: for status, never for a safety decision."""


@runtime_checkable
class FocusDriver(Device, Protocol):
    """The HIFU driver's electronic focus steering."""

    async def set_focus(self, offset_mm: tuple[float, float, float]) -> None:
        """Steer the focus by an offset from the geometric focus, mm (read back; DeviceError on failure)."""
