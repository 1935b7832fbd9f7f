"""The cycle watchdog: beside the cycle, not inside it.

It runs in a thread of its own (no event loop) with **its own connection** to the power
output, an :class:`~safety.off_line.OffLine` (the Modbus trip line), and reads only what the cycle publishes: its
last sign of life. That is the end of a cycle, and every 10 ms while it waits for frames,
since a wait is not a hang (stale frames are the cycle's own fault, at 1.5 frame periods).
When the cycle has shown none for ``deadline_s`` (a blocked event loop, a stage that never
returns, a crashed task), it:

* writes the safe state (level 0, enable off) through that line, confirmed and read back;
* sets :attr:`tripped`, which the cycle checks before any power write;
* latches a ``cycle_silent`` fault in the supervisor through the main loop.

A cycle write already in flight when it tripped could land after its safe state, so it writes
the safe state once more after ``settle_s`` (the cycle's write timeout). It re-arms when the
cycle publishes again; the fault stays latched until the operator acknowledges it.

**Off from any thread.** :meth:`off_now` sends the safe state through the trip line in the
caller's own thread, at once: the cycle calls it the moment a plane's frame or its verdict
turns power off, and a driver's listener thread (:meth:`request_off`, which also latches the
fault) the moment it hears an EMCY. This thread is woken to confirm that write and book it.
The :attr:`checks` (e.g. a drive's heartbeat overdue) run at every poll, here.

Its line is part of the interlocks (:attr:`ready`): power may be on only while it is up. When
a safe off through it fails (a module that refuses writes), the line is dropped. It is made
again only once the main output has been reconnected and verified since (``output_epoch``,
the main output's count of verified connects, None while it is not healthy), or, while the
main output is healthy, every ``retry_s`` (1 s). A watchdog that kept reconnecting to a module that
refuses writes would keep feeding the module's host watchdog, the next layer, which acts only
on silence.

A blocked event loop or a wedged cycle task cannot stop it: the thread needs neither. A dead
process stops it too, which is what the output module's own host watchdog is for.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import structlog

from safety.off_line import OffLine

log = structlog.get_logger("watchdog")


@dataclass
class _LoopState:
    """What the watchdog's thread remembers from one poll to the next."""

    seen: float | None = None  # the cycle's last sign of life when it tripped (re-arm once it is newer)
    t_settle: float | None = None  # when to write the safe state once more, over a cycle write in flight
    drop_seen: bool = False  # this thread has seen its line down (since it was last up)
    epoch_seen: int | None = None  # the main output's epoch then, or at the last attempt to remake the line
    t_retry: float = 0.0  # the next attempt to remake the line while the main output is healthy


class CycleWatchdog:
    """The cycle watchdog thread over its own off line (see the module docstring).

    ``last_published`` returns the cycle's last sign of life (CLOCK_MONOTONIC, None before the
    first); ``make_line`` makes the watchdog's own :class:`OffLine` in its thread (None: there
    is none, and ``on_trip`` must turn power off through the main loop); ``on_trip`` hears
    every trip (from this thread); ``output_epoch`` is the main output's count of verified
    connects (None while it is not healthy); ``on_fast_off`` latches a driver's fault after its
    off (:meth:`request_off`).
    """

    def __init__(
        self,
        last_published: Callable[[], float | None],
        make_line: Callable[[], OffLine] | None,
        deadline_s: float,
        on_trip: Callable[[str], None],
        poll_s: float = 0.002,
        settle_s: float = 0.05,
        output_epoch: Callable[[], int | None] = lambda: 0,
        on_fast_off: Callable[[str], None] | None = None,
        retry_s: float = 1.0,
    ):
        self.last_published = last_published
        self.settle_s = settle_s
        self.on_fast_off = on_fast_off  # latches a driver's fault (through the main loop) after its off
        self.output_epoch = output_epoch
        self.retry_s = retry_s
        self._line: OffLine | None = None
        self.make_line = make_line  # None: no line of its own (the simulated room's output, Modbus RTU)
        self.deadline_s = deadline_s
        self.on_trip = on_trip
        self.poll_s = poll_s
        self.tripped = threading.Event()
        self.trips: list[tuple[float, float]] = []  # (detected at, power-off confirmed at), monotonic
        self.error: str | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._wake = threading.Event()
        self._offs: collections.deque[tuple[str, bool]] = collections.deque()  # (reason, latch it)
        self.fast_offs: list[tuple[float, str]] = []  # (confirmed at, reason)
        #: request_off calls, and how many of them the main loop has latched (on_fast_off's job):
        #: while they differ, the cycle writes no power (it may not have seen the fault yet)
        self.offs_requested = 0
        self.offs_latched = 0
        self._count_lock = threading.Lock()
        #: thread-safe checks run at every poll: each returns the reason to turn power off now
        #: (e.g. a drive's heartbeat overdue, as its CAN listener heard it), or None
        self.checks: list[Callable[[float], str | None]] = []
        self._fired: set[object] = set()
        self._thread = threading.Thread(target=self._run, name="cycle-watchdog", daemon=True)

    def start(self, timeout: float = 5.0) -> None:
        """Start the thread and wait until its line is made (RuntimeError when it cannot be)."""
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("the cycle watchdog did not start")
        if self.error:
            raise RuntimeError(f"the cycle watchdog cannot reach the power output: {self.error}")

    def off_now(self, reason: str) -> bool:
        """Any thread: the safe state goes out through the trip line now, in this thread (one
        non-blocking send); this watchdog's thread then confirms it. False when there is no
        line (the caller's own verified write is then the off path)."""
        return self._off(reason, latch=False)

    def request_off(self, reason: str) -> None:
        """Any thread: :meth:`off_now`, and the fault latched through the main loop as well
        (a driver's listener thread hearing an EMCY), so that power stays off. Until the loop
        has latched it (``on_fast_off`` adds one to :attr:`offs_latched`), :attr:`off_pending`
        holds the cycle's power writes off."""
        with self._count_lock:
            self.offs_requested += 1
        self._off(reason, latch=True)

    def _off(self, reason: str, latch: bool) -> bool:
        line = self._line
        sent = line is not None and line.trip(reason)
        if line is not None or latch:  # this thread confirms the write, and books the latch
            self._offs.append((reason, latch))
            self._wake.set()
        return sent

    @property
    def off_pending(self) -> bool:
        """A driver asked for power off and the main loop has not latched it yet."""
        return self.offs_requested != self.offs_latched

    @property
    def last_trip_t(self) -> float | None:
        """When this watchdog's own line last sent an enable off (CLOCK_MONOTONIC), None if never;
        any thread (one attribute read each)."""
        line = self._line
        return getattr(line, "t_trip", None) if line is not None else None

    @property
    def last_level0_t(self) -> float | None:
        """When this watchdog's own line last sent a safe off's level 0 (CLOCK_MONOTONIC), None
        if never; any thread."""
        line = self._line
        return getattr(line, "t_level0", None) if line is not None else None

    @property
    def ready(self) -> bool:
        """Running, and (for a line of its own) connected: the independent off path is there."""
        if not self._thread.is_alive() or self._stop.is_set() or self.error:
            return False
        return self.make_line is None or (self._line is not None and self._line.connected)

    def stop(self) -> None:
        """Stop the thread (its line writes the safe state as it closes); safe if never started."""
        self._stop.set()
        self._wake.set()
        if self._thread.ident is not None:
            self._thread.join(timeout=5)

    # -- the watchdog's thread ----------------------------------------------------------
    def _run(self) -> None:
        line = None
        if self.make_line is not None:
            try:
                line = self.make_line()
                line.connect()
            except Exception as exc:
                self.error = str(exc)
                self._ready.set()
                return
            self._line = line
        self._ready.set()
        try:
            self._loop(line)
        finally:
            if line is not None:
                line.close()

    def _loop(self, line: OffLine | None) -> None:
        st = _LoopState()
        while not self._stop.is_set():
            self._wake.wait(self.poll_s)
            self._wake.clear()
            now = time.monotonic()
            self._run_checks(now)
            self._confirm_offs(line, st)
            self._settle(line, st, now)
            t = self.last_published()
            if t is None:
                continue
            if self.tripped.is_set():
                if st.seen is not None and t > st.seen:  # publishing again: re-arm (the fault stays latched)
                    self.tripped.clear()
                continue
            if line is not None and not line.connected:
                self._remake(line, st, now)
                continue
            st.drop_seen = False
            if now - t > self.deadline_s:
                self._trip(line, st, now, t)

    def _run_checks(self, now: float) -> None:
        """Each check that newly gives a reason turns power off (once, until it clears)."""
        for check in self.checks:
            try:
                why = check(now)
            except Exception:
                why = None
            key = getattr(check, "__self__", check)  # a bound method: one entry per device
            if why and key not in self._fired:
                self._fired.add(key)
                self.request_off(why)
            elif not why:
                self._fired.discard(key)

    def _confirm_offs(self, line: OffLine | None, st: _LoopState) -> None:
        """Book the offs sent from other threads: latch the drivers' faults, then confirm the
        safe state through the line (and write it again after ``settle_s``)."""
        if not self._offs:
            return
        reasons = []
        while self._offs:
            reason, latch = self._offs.popleft()
            reasons.append(reason)
            if latch and self.on_fast_off is not None:
                try:
                    self.on_fast_off(reason)
                except Exception as exc:  # the main loop is gone (shutting down): the off write below still goes
                    log.warning("watchdog_callback_failed", error=repr(exc))
        if line is not None and line.connected and line.safe_off():  # confirms the trip, writes again, reads back
            t = time.monotonic()
            self.fast_offs.extend((t, r) for r in reasons)
            st.t_settle = t + self.settle_s  # over a cycle write in flight

    def _settle(self, line: OffLine | None, st: _LoopState, now: float) -> None:
        """Once ``settle_s`` after an off: the safe state again, over any cycle write that was in flight."""
        if st.t_settle is not None and now >= st.t_settle:
            st.t_settle = None
            if line is not None and line.connected:
                line.safe_off()

    def _remake(self, line: OffLine, st: _LoopState, now: float) -> None:
        """The line was dropped (a failed safe off): power is held off (not ready) until it is
        back. Make it again only once the main output is healthy, at once when it has been
        reconnected and verified since, else every ``retry_s``: never feed a module that
        refuses writes."""
        epoch = self.output_epoch()
        if not st.drop_seen:  # not at once: the main output may not have seen the failure yet
            st.drop_seen, st.epoch_seen, st.t_retry = True, epoch, now + self.retry_s
        if epoch is not None and (epoch != st.epoch_seen or now >= st.t_retry):
            st.t_retry, st.epoch_seen = now + self.retry_s, epoch
            try:
                line.connect()  # writes the safe state: power is off here anyway
            except Exception as exc:
                log.warning("tripline_reconnect_failed", error=str(exc), retry_s=self.retry_s)

    def _trip(self, line: OffLine | None, st: _LoopState, now: float, t: float) -> None:
        """The cycle has been silent past the deadline: the safe state through the line, the
        trip booked and reported."""
        self.tripped.set()
        st.seen = t
        if line is not None:
            if not line.connected:
                try:
                    line.connect()  # connect writes the safe state
                except Exception:
                    pass
            else:
                line.safe_off()
            st.t_settle = time.monotonic() + self.settle_s
        self.trips.append((now, time.monotonic()))
        detail = f"no cycle for {(now - t) * 1e3:.0f} ms (limit {self.deadline_s * 1e3:.0f} ms)"
        log.error("cycle_watchdog_trip", detail=detail, independent=line is not None)
        try:
            self.on_trip(detail)
        except Exception as exc:  # the main loop is gone: power is off already
            log.warning("watchdog_callback_failed", error=repr(exc))
