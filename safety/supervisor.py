"""The operator state machine: DISARMED -> ARMED -> IRRADIATING, with latched faults.

* arm: DISARMED -> ARMED, refused while a fault is latched; expires after ``arm_timeout_s``.
* fire: ARMED -> IRRADIATING (two-step arming: fire is refused unless armed and unexpired).
* stop: any state -> DISARMED, always accepted.
* fault: any state -> DISARMED, and the fault latches.
* acknowledge: clears latched faults; never re-energises: whatever the mode was, it is
  DISARMED after (a fault or stop that failed half-way cannot leave it IRRADIATING).

The service always starts DISARMED. Pure state and arithmetic; the clock is passed in.

**No transition fails.** The mode changes first; the log line, the treatment record and the
observer follow, each on its own: a record that cannot be written (disk full, EIO, a read-only
filesystem) latches the fault ``record_failed`` and raises nothing out of stop, fault,
acknowledge or tick.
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
    armed_by: str | None = None  # the operator (user) who armed
    fire_by_other_operator: bool = False  # default: who armed must fire
    record: AuditTrail | None = None  # a TreatmentRecord: every mode change, fault and acknowledgement
    on_event: Callable[..., None] | None = None  # a callable(kind, **data), e.g. the session recorder's events

    def _to(self, mode: Mode, **why) -> None:
        old = self.mode
        self.mode = mode  # first: nothing below can keep the mode from changing
        if mode is not Mode.ARMED:
            self.armed_at = None
        if mode is not old:
            self._log("warning", "safety_mode", old=old.value, new=mode.value, **why)
            self._write("mode", old.value, mode.value, **why)
            self._notify("mode", old=old.value, new=mode.value, **why)

    def _log(self, level: str, event: str, **kw) -> None:
        try:
            getattr(log, level)(event, **kw)
        except Exception:
            pass  # logs.SafeStream already never raises; a renderer that does must not stop a transition

    def _write(self, what: str, *args, **kw) -> None:
        """One treatment-record line; a failure latches ``record_failed`` (never raises)."""
        if self.record is None:
            return
        try:
            getattr(self.record, what)(*args, **kw)
        except Exception as exc:  # TreatmentRecord itself never raises; another record might
            self.record_failed(f"treatment record: {what}: {exc!r}")

    def record_failed(self, detail: str) -> None:
        """The treatment record or the log cannot be written: latch ``record_failed`` and
        disarm, without writing to the record (that is what failed)."""
        if "record_failed" not in self.faults:
            self.faults["record_failed"] = detail
            self._log("error", "fault_latched", fault="record_failed", detail=detail)
            self._notify("fault", kind="record_failed", detail=detail)
        if self.mode is not Mode.DISARMED:
            old, self.mode, self.armed_at = self.mode, Mode.DISARMED, None
            self._log("warning", "safety_mode", old=old.value, new="DISARMED", reason="record_failed")
            self._notify("mode", old=old.value, new="DISARMED", reason="record_failed")

    def _notify(self, event: str, **data) -> None:
        """Tell an observer (the session recorder); an observer's failure never stops a
        transition or a fault latch."""
        if self.on_event is None:
            return
        try:
            self.on_event(event, **data)
        except Exception as exc:
            log.error("observer_failed", event=event, error=repr(exc))

    def arm(self, now: float, who: str = "operator", operator: str | None = None) -> tuple[bool, str]:
        """DISARMED -> ARMED, refused while a fault is latched: (done, why not). ``operator``:
        the user arming (the control socket's peer), whom fire then compares."""
        if self.faults:
            return False, f"faults latched: {sorted(self.faults)}; acknowledge first"
        if self.mode is not Mode.DISARMED:
            return False, f"cannot arm from {self.mode.value}"
        self._to(Mode.ARMED, by=who)
        self.armed_at = now
        self.armed_by = operator
        return True, ""

    def fire(self, now: float, who: str = "operator", operator: str | None = None) -> tuple[bool, str]:
        """ARMED (unexpired) -> IRRADIATING: (done, why not). Unless ``fire_by_other_operator``,
        only the operator who armed may fire."""
        self.tick(now)
        if self.mode is not Mode.ARMED:
            return False, f"cannot fire from {self.mode.value}: arm first"
        if not self.fire_by_other_operator and self.armed_by is not None and operator != self.armed_by:
            return False, (
                f"armed by {self.armed_by}: the operator who armed must fire (control.fire_by_other_operator)"
            )
        self._to(Mode.IRRADIATING, by=who)
        return True, ""

    def stop(self, who: str = "operator", reason: str = "stop") -> None:
        """Any mode -> DISARMED; always accepted."""
        self._to(Mode.DISARMED, by=who, reason=reason)

    def fault(self, kind: str, detail: str = "") -> None:
        """Latch a fault and disarm. Repeats of a latched kind are not logged again."""
        if kind == "record_failed":
            self.record_failed(detail)
            return
        if kind not in self.faults:
            self.faults[kind] = detail
            self._log("error", "fault_latched", fault=kind, detail=detail)
            self._write("fault", kind, detail)
            self._notify("fault", kind=kind, detail=detail)
        self._to(Mode.DISARMED, reason=kind)

    def acknowledge(self, who: str = "operator") -> list[str]:
        """Clear the latched faults; the mode is DISARMED after, whatever it was."""
        self._to(Mode.DISARMED, by=who, reason="acknowledge")
        cleared = sorted(self.faults)
        self.faults.clear()
        if cleared:
            self._log("warning", "faults_acknowledged", faults=cleared, by=who)
            self._write("acknowledged", cleared, who)
        return cleared

    def tick(self, now: float) -> None:
        """Let an unfired arming expire."""
        if self.mode is Mode.ARMED and self.armed_at is not None and now - self.armed_at > self.arm_timeout_s:
            self._to(Mode.DISARMED, reason="arming_expired")

    @property
    def irradiating(self) -> bool:
        """IRRADIATING with no fault latched."""
        return self.mode is Mode.IRRADIATING and not self.faults
