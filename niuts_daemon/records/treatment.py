"""The per-session treatment record: every arm, fire, power change, fault, acknowledgement and
stop, with the reason and the values that caused it, as JSON lines appended to one file per
session and flushed to disk (fsync) line by line, so that a power loss loses none of what was
written. The last line of a finished session holds its totals; a session without one ended
abnormally, and its lines up to the loss are still there.

Totals: irradiation time (s), energy delivered as level x seconds (the drive level is a
fraction of the calibrated full scale, so level-seconds x the full-scale acoustic power is
the energy), number of power-on periods, faults, and why the session stopped.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


class TreatmentRecord:
    def __init__(self, directory: str | Path, session: str | None = None):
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
        self.write("session_start", pid=os.getpid())

    def write(self, event: str, **values) -> None:
        line = {"t_wall": time.time(), "t_mono": time.monotonic(), "event": event, **values}
        os.write(self._fd, (json.dumps(line, default=str) + "\n").encode())
        os.fsync(self._fd)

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
        self.write("mode", old=old, new=new, **why)

    def fault(self, kind: str, detail: str) -> None:
        self.faults.append(kind)
        self.write("fault", kind=kind, detail=detail)

    def acknowledged(self, faults: list[str], who: str) -> None:
        self.write("acknowledge", faults=faults, by=who)

    def close(self, why: str) -> None:
        self.power(0.0, False, ("session_end",))
        self.write(
            "session_end",
            why=why,
            irradiation_s=round(self.irradiation_s, 6),
            energy_level_s=round(self.energy_level_s, 6),
            on_periods=self.on_periods,
            faults=self.faults,
        )
        os.close(self._fd)


def read(path: str | Path) -> list[dict]:
    """The record's lines (a torn last line, from a power loss mid-write, is dropped)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out
