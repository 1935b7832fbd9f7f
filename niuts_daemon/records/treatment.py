"""The per-session treatment record: every arm, fire, power change, fault, acknowledgement and
stop, with the reason and the values that caused it, as JSON lines appended to one file per
session and flushed to disk (fsync) line by line, so that a power loss loses none of what was
written. The last line of a finished session holds its totals; a session without one ended
abnormally, and its lines up to the loss are still there.

Totals: irradiation time (s), energy delivered as level x seconds (the drive level is a
fraction of the calibrated full scale, so level-seconds x the full-scale acoustic power is
the energy), number of power-on periods, faults, and why the session stopped.

**A write that fails never raises** (disk full, an I/O error, a read-only filesystem): the
record is kept for the treatment's sake, never the other way round. The first failure (and the
first after writes succeeded again) is handed to :attr:`on_failure`, which the service uses to
latch the fault ``record_failed``; the totals are still counted in memory, and every later
line is tried again.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import structlog

log = structlog.get_logger("treatment_record")


class TreatmentRecord:
    """One session's record (JSON lines, fsync'd); see the module docstring."""

    def __init__(
        self, directory: str | Path, session: str | None = None, on_failure: Callable[[str], None] | None = None
    ):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.session = session or time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.path = self.dir / f"treatment-{self.session}.jsonl"
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o640)
        self.level = 0.0
        self.enable = False
        self.t_on: float | None = None
        self.irradiation_s = 0.0
        self.energy_level_s = 0.0
        self.on_periods = 0
        self.faults: list[str] = []
        self._t_level = time.monotonic()
        self.on_failure = on_failure
        self.error: str | None = None  # the last write failure, while writes fail
        self.lines_lost = 0
        self.write("session_start", pid=os.getpid())

    def write(self, event: str, **values) -> bool:
        """Append one line and fsync it. Never raises: False when it could not be written."""
        try:
            line = {"t_wall": time.time(), "t_mono": time.monotonic(), "event": event, **values}
            data = (json.dumps(line, default=str) + "\n").encode()
            if self._fd < 0:
                raise OSError("the record is closed")
            n = os.write(self._fd, data)
            if n != len(data):
                raise OSError(f"short write: {n} of {len(data)} bytes")
            os.fsync(self._fd)
        except (OSError, ValueError, TypeError) as exc:
            self.lines_lost += 1
            first = self.error is None
            self.error = f"{self.path}: {event}: {exc}"
            if first:
                self._failed(self.error)
            return False
        self.error = None
        return True

    def _failed(self, why: str) -> None:
        try:
            log.error("treatment_record_failed", error=why)
        except Exception:
            pass
        if self.on_failure is not None:
            try:
                self.on_failure(why)
            except Exception as exc:  # the record's observer must not take STOP or a fault down with it
                try:
                    log.error("treatment_record_observer_failed", error=repr(exc))
                except Exception:
                    pass

    def power(self, level: float, enable: bool, reasons=(), **values) -> None:
        """Call with every power write; only changes are recorded."""
        now = time.monotonic()
        on = enable and level > 0
        was_on = self.enable and self.level > 0
        if was_on:
            dt = now - self._t_level
            self.irradiation_s += dt
            self.energy_level_s += self.level * dt
        self._t_level = now
        if (level, enable) == (self.level, self.enable):
            return
        if on and not was_on:
            self.on_periods += 1
        self.level, self.enable = level, enable
        self.write("power", level=level, enable=enable, reasons=list(reasons), **values)

    def mode(self, old: str, new: str, **why) -> None:
        """A mode change, with why."""
        self.write("mode", old=old, new=new, **why)

    def fault(self, kind: str, detail: str) -> None:
        """A latched fault."""
        self.faults.append(kind)
        self.write("fault", kind=kind, detail=detail)

    def acknowledged(self, faults: list[str], who: str) -> None:
        """Faults acknowledged, by whom."""
        self.write("acknowledge", faults=faults, by=who)

    def close(self, why: str) -> None:
        """The totals, then close (never raises)."""
        self.power(0.0, False, ("session_end",))
        self.write(
            "session_end",
            why=why,
            irradiation_s=round(self.irradiation_s, 6),
            energy_level_s=round(self.energy_level_s, 6),
            on_periods=self.on_periods,
            faults=self.faults,
        )
        if self._fd >= 0:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = -1


def read(path: str | Path) -> list[dict]:
    """The record's lines (a torn last line, from a power loss mid-write, is dropped)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out
