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
                 settle_s: float = 0.05, output_healthy: Callable[[], bool] = lambda: True,
                 on_fast_off: Callable[[str], None] | None = None):
        self.last_published = last_published
        self.settle_s = settle_s
        self.on_fast_off = on_fast_off  # latches the fault (through the main loop) after a fast off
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
        self._off_request = threading.Event()
        self._off_reason = ""
        self.fast_offs: list[tuple[float, str]] = []  # (written at, reason)
        #: thread-safe checks run at every poll: each returns the reason to turn power off now
        #: (e.g. a drive's heartbeat overdue, as its CAN listener heard it), or None
        self.checks: list[Callable[[float], str | None]] = []
        self._fired: set[str] = set()
        self._thread = threading.Thread(target=self._run, name="cycle-watchdog", daemon=True)

    def start(self, timeout: float = 5.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("the cycle watchdog did not start")
        if self.error:
            raise RuntimeError(f"the cycle watchdog cannot reach the power output: {self.error}")

    def request_off(self, reason: str) -> None:
        """Thread-safe: write the safe state through the watchdog's own connection at its next
        poll (2 ms), whatever the event loop is doing. A driver's listener thread calls this
        the moment it hears of a fault (an EMCY); the fault is latched through the loop as
        usual, so power stays off."""
        self._off_reason = reason
        self._off_request.set()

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
                for check in self.checks:
                    try:
                        why = check(now)
                    except Exception:
                        why = None
                    key = getattr(check, "__self__", check)
                    if why and key not in self._fired:
                        self._fired.add(key)
                        self.request_off(why)
                    elif not why:
                        self._fired.discard(key)
                if self._off_request.is_set():
                    self._off_request.clear()
                    if self.on_fast_off is not None:
                        try:
                            self.on_fast_off(self._off_reason)
                        except Exception as exc:  # the main loop is gone (shutting down): the off write below still goes
                            log.warning("watchdog_callback_failed", error=repr(exc))
                    if out is not None and out.client is not None:
                        await out.safe_off()
                        self.fast_offs.append((time.monotonic(), self._off_reason))
                        t_settle = time.monotonic() + self.settle_s  # over a cycle write in flight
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
                    try:
                        self.on_trip(detail)
                    except Exception as exc:  # the main loop is gone: power is off already
                        log.warning("watchdog_callback_failed", error=repr(exc))
        finally:
            if out is not None:
                await out.close()
