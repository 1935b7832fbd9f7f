"""What the cycle watchdog needs of its own off path: a line to the power output, owned by
its thread, that only ever writes the safe state.

The drivers implement it (the Modbus TCP trip line, ``drivers/power/tripline.py``); tests
use an in-memory one. ``safety`` declares it so that it imports no driver: any object with
these members will do.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class OffLine(Protocol):
    """A connection of the watchdog's own to the power output, for the safe state only.

    ``trip`` may be called from any thread and never blocks; every other call comes from the
    watchdog's thread (the line's owner).
    """

    @property
    def connected(self) -> bool:
        """True while the line is up (a failed safe off drops it)."""

    def connect(self) -> None:
        """(Re)connect and write the safe state, confirmed and read back; raise on failure."""

    def trip(self, reason: str = "") -> bool:
        """Send the enable off now, from any thread, without blocking. True when it went out
        (or an off of this line is already in flight); False when the line is down."""

    def safe_off(self) -> bool:
        """The whole safe state (enable off, level 0), confirmed and read back. Never raises;
        False (and the line dropped) on failure."""

    def close(self) -> None:
        """Write the safe state and close. Safe to call more than once."""
