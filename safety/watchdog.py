"""The cycle watchdog: beside the cycle, not inside it.

It runs in a thread of its own, with its own event loop and **its own connection** to the
power output, and reads only what the cycle publishes: its last sign of life (the end of a
cycle, and every 10 ms while it waits for frames, since a wait is not a hang; stale frames
are the cycle's own fault, at 2 frame periods). When the cycle has shown none for
``deadline_s`` (a blocked event loop, a stage that never returns, a crashed task) it writes the safe state (level 0, enable off) through that connection, bounded by
the request timeout, sets :attr:`tripped` (which the cycle checks before any power write) and
latches a ``cycle_silent`` fault in the supervisor through the main loop. It re-arms when the
cycle publishes again; the fault stays latched until the operator acknowledges it.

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
                 deadline_s: float, on_trip: Callable[[str], None], poll_s: float = 0.002):
        self.last_published = last_published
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
        except Exception as exc:
            self.error = str(exc)
            self._ready.set()
            return
        self._ready.set()
        seen = None
        try:
            while not self._stop.is_set():
                await asyncio.sleep(self.poll_s)
                t = self.last_published()
                now = time.monotonic()
                if t is None:
                    continue
                if self.tripped.is_set():
                    if seen is not None and t > seen:  # publishing again: re-arm (the fault stays latched)
                        self.tripped.clear()
                    continue
                if out is not None and out.client is None and not self.tripped.is_set():
                    # its connection was dropped (a failed safe off): get it back while the
                    # cycle is alive, so that it is there for the next trip
                    try:
                        await asyncio.wait_for(out.connect(), 0.5)  # writes the safe state once: an interruption, never a risk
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
                    self.trips.append((now, time.monotonic()))
                    detail = f"no cycle for {(now - t) * 1e3:.0f} ms (limit {self.deadline_s * 1e3:.0f} ms)"
                    log.error("cycle_watchdog_trip", detail=detail, independent=out is not None)
                    self.on_trip(detail)
        finally:
            if out is not None:
                await out.close()
