"""What the motor axes share beyond the lifecycle: the setpoint guard and the fast off path."""

from __future__ import annotations

import math

from drivers.base import AxisSpec, LatePolicy, OffRequest
from drivers.errors import DeviceError
from drivers.lifecycle import LifecycleMixin


class AxisBase(LifecycleMixin):
    """Base of the :class:`~drivers.base.MotorAxis` backends."""

    spec: AxisSpec
    #: called from the driver's own listener thread (thread-safe) the moment it hears of a
    #: fault, with the reason: the cycle watchdog's connection writes the safe state at once,
    #: without waiting for the event loop (which may be in the middle of a cycle)
    _fast_off: OffRequest | None = None
    #: called on the event loop when a reply is late (kind, detail): True when the daemon
    #: tolerates it (power off, no latch; the axis is in doubt until its reports are in time
    #: again), False when it must fault. None: every late reply faults
    _late_policy: LatePolicy | None = None
    _doubt: str = ""

    def set_fast_off(self, off: OffRequest | None) -> None:
        """Have ``off(reason)`` called from the driver's listener thread the moment it hears of a fault."""
        self._fast_off = off

    def set_late_policy(self, policy: LatePolicy | None) -> None:
        """Have ``policy(kind, detail)`` say whether a late reply only withholds power (True)."""
        self._late_policy = policy

    @property
    def in_doubt(self) -> str:
        """Why the axis's reports cannot back power right now ("" when they can): a late reply
        it tolerates, until the line is in step and a report came in time."""
        return self._doubt

    def heartbeat_overdue(self, now: float) -> str | None:
        """Default: a drive without a heartbeat of its own is never overdue."""
        return None

    def _guard(self, setpoint: float, within_range: bool = True) -> None:
        """Refuse a non-finite setpoint, and (``within_range``) one outside the joint's range."""
        if not math.isfinite(setpoint):
            raise DeviceError(self.name, f"refusing non-finite setpoint {setpoint!r}")
        lo, hi = self.spec.min, self.spec.max
        if within_range and not lo <= setpoint <= hi:
            raise DeviceError(self.name, f"refusing setpoint {setpoint:.4f} outside [{lo:g}, {hi:g}]")
