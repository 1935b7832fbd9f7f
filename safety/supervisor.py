"""The operator state machine: DISARMED -> ARMED -> IRRADIATING, with latched faults.

* arm: DISARMED -> ARMED, refused while a fault is latched; expires after ``arm_timeout_s``.
* fire: ARMED -> IRRADIATING (two-step arming: fire is refused unless armed and unexpired).
* stop: any state -> DISARMED, always accepted.
* fault: any state -> DISARMED, and the fault latches.
* acknowledge: clears latched faults; never re-energises (the state stays DISARMED).

The service always starts DISARMED. Pure state and arithmetic; the clock is passed in.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import structlog

log = structlog.get_logger("safety")


class Mode(enum.Enum):
    """The operator's mode: power may be on only while IRRADIATING."""

    DISARMED = "DISARMED"
    ARMED = "ARMED"
    IRRADIATING = "IRRADIATING"


class AuditTrail(Protocol):
    """Where the supervisor writes its changes (the treatment record)."""

    def mode(self, old: str, new: str, **why: Any) -> None:
        """A mode change, with why."""

    def fault(self, kind: str, detail: str) -> None:
        """A fault latched."""

    def acknowledged(self, faults: list[str], who: str) -> None:
        """Faults acknowledged, by whom."""


@dataclass
class Supervisor:
    """Holds the mode and the latched faults. Every change is logged (the audit trail)."""

    arm_timeout_s: float = 30.0
    mode: Mode = Mode.DISARMED
    faults: dict[str, str] = field(default_factory=dict)  # kind -> first detail
    armed_at: float | None = None
    record: AuditTrail | None = None  # a TreatmentRecord: every mode change, fault and acknowledgement
    on_event: Callable[..., None] | None = None  # a callable(kind, **data), e.g. the session recorder's events

    def _to(self, mode: Mode, **why) -> None:
        if mode is not self.mode:
            log.warning("safety_mode", old=self.mode.value, new=mode.value, **why)
            if self.record is not None:
                self.record.mode(self.mode.value, mode.value, **why)
            self._notify("mode", old=self.mode.value, new=mode.value, **why)
            self.mode = mode
        if mode is not Mode.ARMED:
            self.armed_at = None

    def _notify(self, event: str, **data) -> None:
        """Tell an observer (the session recorder); an observer's failure never stops a
        transition or a fault latch."""
        if self.on_event is None:
            return
        try:
            self.on_event(event, **data)
        except Exception as exc:
            log.error("observer_failed", event=event, error=repr(exc))

    def arm(self, now: float, who: str = "operator") -> tuple[bool, str]:
        """DISARMED -> ARMED, refused while a fault is latched; (ok, why not)."""
        if self.faults:
            return False, f"faults latched: {sorted(self.faults)}; acknowledge first"
        if self.mode is not Mode.DISARMED:
            return False, f"cannot arm from {self.mode.value}"
        self._to(Mode.ARMED, by=who)
        self.armed_at = now
        return True, ""

    def fire(self, now: float, who: str = "operator") -> tuple[bool, str]:
        """ARMED (and unexpired) -> IRRADIATING; (ok, why not)."""
        self.tick(now)
        if self.mode is not Mode.ARMED:
            return False, f"cannot fire from {self.mode.value}: arm first"
        self._to(Mode.IRRADIATING, by=who)
        return True, ""

    def stop(self, who: str = "operator", reason: str = "stop") -> None:
        """Any mode -> DISARMED; always accepted."""
        self._to(Mode.DISARMED, by=who, reason=reason)

    def fault(self, kind: str, detail: str = "") -> None:
        """Latch a fault and disarm. Repeats of a latched kind are not logged again."""
        if kind not in self.faults:
            self.faults[kind] = detail
            log.error("fault_latched", fault=kind, detail=detail)
            if self.record is not None:
                self.record.fault(kind, detail)
            self._notify("fault", kind=kind, detail=detail)
        self._to(Mode.DISARMED, reason=kind)

    def acknowledge(self, who: str = "operator") -> list[str]:
        """Clear the latched faults (the mode stays DISARMED); the kinds cleared."""
        cleared = sorted(self.faults)
        if cleared:
            log.warning("faults_acknowledged", faults=cleared, by=who)
            if self.record is not None:
                self.record.acknowledged(cleared, who)
        self.faults.clear()
        return cleared

    def tick(self, now: float) -> None:
        """Let an unfired arming expire."""
        if self.mode is Mode.ARMED and self.armed_at is not None and now - self.armed_at > self.arm_timeout_s:
            self._to(Mode.DISARMED, reason="arming_expired")

    @property
    def irradiating(self) -> bool:
        """IRRADIATING with no fault latched."""
        return self.mode is Mode.IRRADIATING and not self.faults
