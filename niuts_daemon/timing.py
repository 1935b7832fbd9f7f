"""The cycle's stopwatch: each stage timed by one context, the whole cycle against its budget.

A cycle is timed from the moment its frames were all in (``p0``) to the end of its device
writes. Tracking done while the frames were still arriving (a plane tracked the moment its
frame came, before its partner's) happened before ``p0``: it is *credited* to the track stage
and to the cycle, so that early work is never free.

Each stage is timed twice: on the wall clock (``ms``), which the budget judges, and on the
calling thread's CPU clock (``cpu_ms``, ``time.thread_time``). Their difference is the time the
stage was not running: descheduled for another process or thread, or waiting for the
interpreter lock or a device. A late cycle says which of the two overran.

    clock = StageClock()
    with clock.stage("track"):
        ...
    clock.credit("track", early_s)
    if clock.over(budget_s): ...
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

#: the timed stages of one cycle, in order (``acquire`` is the frames' age at the cycle's start)
STAGES = ("acquire", "track", "locate", "servo", "safety", "write")


class StageClock:
    """Stage times (ms) of one cycle and its elapsed time, on ``time.perf_counter``."""

    __slots__ = ("p0", "t0", "ms", "cpu_ms", "early_s")

    def __init__(self) -> None:
        self.t0 = time.monotonic()  # CLOCK_MONOTONIC: compared with the frames' capture times
        self.p0 = time.perf_counter()
        self.ms: dict[str, float] = {}
        self.cpu_ms: dict[str, float] = {}  # this thread's CPU time per stage (acquire: none)
        self.early_s = 0.0  # work done for this cycle before p0

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block as stage ``name`` (an exception still records its time)."""
        if name not in STAGES:
            raise ValueError(f"unknown stage {name!r}: one of {', '.join(STAGES)}")
        p, c = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - p) * 1e3
            self.cpu_ms[name] = self.cpu_ms.get(name, 0.0) + (time.thread_time() - c) * 1e3

    def credit(self, name: str, seconds: float, cpu_s: float = 0.0) -> None:
        """Add work done for this cycle before it started (early tracking: ``seconds`` of wall
        time, ``cpu_s`` of it on the CPU) to a stage and to the cycle."""
        self.ms[name] = self.ms.get(name, 0.0) + seconds * 1e3
        self.cpu_ms[name] = self.cpu_ms.get(name, 0.0) + cpu_s * 1e3
        self.early_s += seconds

    def elapsed_s(self) -> float:
        """Seconds this cycle has taken so far, early work included."""
        return time.perf_counter() - self.p0 + self.early_s

    def over(self, budget_s: float) -> bool:
        """True once the cycle has taken longer than ``budget_s``."""
        return self.elapsed_s() > budget_s
