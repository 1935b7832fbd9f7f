"""The power write's own gate: what changed between the safety verdict and the write.

The cycle judges its verdict, then sends the motion commands, then awaits the verified power
write, and only then publishes. A fault can latch in between: an axis command that raises (the
cycle trips), a device's fault handler that runs on the loop while the cycle awaits (a focus
link error, a drive's EMCY), a driver's off request from its listener thread that the loop has
not latched yet, the cycle watchdog or the guard process tripping. A verdict that allowed power
must not be written after any of them, and one that was written before them must be followed
by an off. What the cycle then publishes (the outcome, status, the session recording, the
treatment record's audit, the plan's dwell and energy) is the verdict as *written*, so that a
spot's dwell counts only what was delivered.

:func:`held` is that gate, pure: the cycle calls it just before the write and again after it
(and after the end-of-cycle hooks and the deadline check).
"""

from __future__ import annotations

from dataclasses import dataclass

from safety.interlocks import Verdict

__all__ = ["SinceVerdict", "held", "is_on"]


@dataclass(frozen=True, slots=True)
class SinceVerdict:
    """What holds now, as the cycle reads it just before (or after) its power write."""

    cuts: tuple[str, ...]  # the offs the cycle itself made since its verdict (its trips, the trip line)
    watchdog_tripped: bool  # the cycle watchdog turned power off: no write may undo it
    off_pending: bool  # a driver asked for off; its fault is on its way to the loop
    guard_ready: bool  # the guard process holds its line and has not tripped (True without a guard)
    irradiating: bool  # the supervisor is IRRADIATING with no fault latched
    faults: tuple[str, ...]  # the latched fault kinds
    devices_active: bool  # every axis and the focus link still ACTIVE


def is_on(v: Verdict) -> bool:
    """The verdict energises the output at all (a level above zero or the enable on)."""
    return v.enable or v.level > 0


def held(verdict: Verdict, now: SinceVerdict) -> Verdict:
    """``verdict`` itself when it is off or nothing forbids it now; otherwise the safe state,
    with every reason that forbids it (named as the interlocks name theirs, where they share one)."""
    if not is_on(verdict):
        return verdict
    why: list[str] = []
    if now.watchdog_tripped:
        why.append("cycle_watchdog")
    if now.off_pending:
        why.append("fast_off_pending")
    if not now.guard_ready:
        why.append("guard_not_ready")
    for c in now.cuts:
        if c not in why:
            why.append(c)
    if now.faults:
        why.append("fault_latched")
    elif not now.irradiating:
        why.append("not_irradiating")
    if not now.devices_active:
        why.append("drive_not_ok")
    if not why:
        return verdict
    return Verdict(0.0, False, tuple(why))
