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


@runtime_checkable
class Device(Protocol):
    """What every device has: a name, a lifecycle state, and idempotent close."""

    name: str

    @property
    def state(self) -> DeviceState: ...

    async def connect(self) -> None:
        """Open the transport and verify the device; ends INACTIVE."""

    async def activate(self) -> None:
        """Allow motion / output; ends ACTIVE."""

    async def deactivate(self) -> None:
        """Stop motion / output and hold; ends INACTIVE."""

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
    def read_back(self) -> tuple[float, bool, float] | None:
        """What the device last reported (level, enable, CLOCK_MONOTONIC time of the read),
        or None while its link is down: for status, never for a safety decision."""


@runtime_checkable
class FocusDriver(Device, Protocol):
    """The HIFU driver's electronic focus steering."""

    async def set_focus(self, offset_mm: tuple[float, float, float]) -> None:
        """Steer the focus by an offset from the geometric focus, mm."""
