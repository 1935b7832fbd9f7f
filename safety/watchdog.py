"""The cycle watchdog: beside the cycle, not inside it.

It runs in a thread of its own, with its own event loop and **its own connection** to the
power output, and reads only what the cycle publishes: its last sign of life (the end of a
cycle, and every 10 ms while it waits for frames, since a wait is not a hang; stale frames
are the cycle's own fault, at 2 frame periods). When the cycle has shown none for
``deadline_s`` (a blocked event loop, a stage that never returns, a crashed task) it writes the safe state (level 0, enable off) through that connection, bounded by
the request timeout, sets :attr:`tripped` (which the cycle checks before any power write) and
latches a ``cycle_silent`` fault in the supervisor through the main loop. A cycle write that
was already in flight when it tripped could land after its safe state, so it writes the safe
state once more after ``settle_s`` (the cycle's write timeout). It re-arms when the cycle
publishes again; the fault stays latched until the operator acknowledges it.

Its connection is part of the interlocks (:attr:`ready`): power may be on only while it is up.
When a safe off through it fails (a module that refuses writes), it is dropped and got back only
once the main output has been reconnected and verified (``output_healthy``), at most once a
second: a watchdog that kept reconnecting to a module that refuses writes would keep feeding
the module's host watchdog, the next layer, which acts only on silence.

A blocked event loop or a wedged cycle task cannot stop it: the thread needs neither. A dead
process stops it too, which is what the output module's own host watchdog is for.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

import structlog

log = structlog.get_logger("watchdog")


class CycleWatchdog:
    def __init__(self, last_published: Callable[[], float | None], make_output: Callable[[], object] | None,
                 deadline_s: float, on_trip: Callable[[str], None], poll_s: float = 0.002,
                 settle_s: float = 0.05, output_healthy: Callable[[], bool] = lambda: True):
        self.last_published = last_published
        self.settle_s = settle_s
        self.output_healthy = output_healthy
        self._out = None
        self.make_output = make_output  # None: no independent connection (the simulated room's output)
        self.deadline_s = deadline_s
        self.on_trip = on_trip
        self.poll_s = poll_s
        self.tripped = threading.Event()
        self.trips: list[tuple[float, float]] = []  # (detected at, power-off written at), monotonic
        self.error: str | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cycle-watchdog", daemon=True)

    def start(self, timeout: float = 5.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("the cycle watchdog did not start")
        if self.error:
            raise RuntimeError(f"the cycle watchdog cannot reach the power output: {self.error}")

    @property
    def ready(self) -> bool:
        """Running, and (for an output of its own) connected: the independent off path is there."""
        if not self._thread.is_alive() or self._stop.is_set() or self.error:
            return False
        return self.make_output is None or (self._out is not None and self._out.client is not None)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        out = None
        try:
            if self.make_output is not None:
                out = self.make_output()
                await out.connect()
                self._out = out
        except Exception as exc:
            self.error = str(exc)
            self._ready.set()
            return
        self._ready.set()
        seen = None
        t_retry = 0.0
        t_settle = None
        try:
            while not self._stop.is_set():
                await asyncio.sleep(self.poll_s)
                t = self.last_published()
                now = time.monotonic()
                if t_settle is not None and now >= t_settle:
                    t_settle = None
                    if out is not None:
                        await out.safe_off()  # over any cycle write that was in flight at the trip
                if t is None:
                    continue
                if self.tripped.is_set():
                    if seen is not None and t > seen:  # publishing again: re-arm (the fault stays latched)
                        self.tripped.clear()
                    continue
                if out is not None and out.client is None:
                    # its connection was dropped (a failed safe off): power is held off (not
                    # ready) until it is back; get it back only once the main output is
                    # healthy again, so that it never feeds a module that refuses writes
                    if now >= t_retry and self.output_healthy():
                        t_retry = now + 1.0
                        try:
                            await asyncio.wait_for(out.connect(), 0.5)  # writes the safe state: power is off here anyway
                        except Exception:
                            pass
                    continue
                if now - t > self.deadline_s:
                    self.tripped.set()
                    seen = t
                    if out is not None:
                        if out.client is None:
                            try:
                                await asyncio.wait_for(out.connect(), 0.2)  # connect writes the safe state
                            except Exception:
                                pass
                        await out.safe_off()
                        t_settle = time.monotonic() + self.settle_s
                    self.trips.append((now, time.monotonic()))
                    detail = f"no cycle for {(now - t) * 1e3:.0f} ms (limit {self.deadline_s * 1e3:.0f} ms)"
                    log.error("cycle_watchdog_trip", detail=detail, independent=out is not None)
                    self.on_trip(detail)
        finally:
            if out is not None:
                await out.close()
