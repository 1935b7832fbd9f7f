"""The cycle watchdog thread over an in-memory off line (drivers.fakes.FakeOffLine): trips
under its deadline, re-arms, confirms offs from other threads, holds power off without its
line and remakes it only when the main output is healthy."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from drivers.fakes import FakeOffLine, FakePowerOutput
from safety.off_line import OffLine
from safety.watchdog import CycleWatchdog


def _until(cond: Callable[[], bool], timeout: float = 2.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.002)
    return cond()


class Cycle:
    """What the watchdog reads of the cycle: its last sign of life."""

    def __init__(self) -> None:
        self.t: float | None = time.monotonic()

    def alive(self) -> None:
        self.t = time.monotonic()


@pytest.fixture
def rig():
    made: list[CycleWatchdog] = []

    def make(line: OffLine | None = None, deadline_s: float = 0.1, **kw) -> tuple[CycleWatchdog, Cycle, list[str]]:
        cycle, trips = Cycle(), []
        wd = CycleWatchdog(
            lambda: cycle.t, (lambda: line) if line is not None else None, deadline_s, trips.append, **kw
        )
        made.append(wd)
        wd.start()
        return wd, cycle, trips

    yield make
    for wd in made:
        wd.stop()


def test_the_fake_is_an_off_line():
    assert isinstance(FakeOffLine(), OffLine)


def test_a_hung_cycle_trips_the_off_line_under_its_deadline(rig):
    out = FakePowerOutput()
    out._output = (0.5, True)  # irradiating when the cycle hangs
    line = FakeOffLine(out)
    wd, cycle, trips = rig(line, deadline_s=0.1)
    cycle.alive()
    t_hang = cycle.t
    assert _until(lambda: bool(trips)), "no trip"
    t_off = line.safe_offs[1]  # [0] is the connect's
    assert wd.tripped.is_set() and out.output == (0.0, False)
    assert t_off - t_hang > 0.1, "tripped before its deadline"
    assert t_off - (t_hang + 0.1) < 0.1, f"off {1e3 * (t_off - t_hang):.0f} ms after the last sign of life"
    assert trips[0].startswith("no cycle for ") and "(limit 100 ms)" in trips[0]
    detected, confirmed = wd.trips[0]
    assert confirmed >= detected


def test_a_live_cycle_never_trips_and_a_silent_one_rearms_when_it_lives_again(rig):
    line = FakeOffLine()
    wd, cycle, trips = rig(line, deadline_s=0.1)
    for _ in range(30):
        cycle.alive()
        time.sleep(0.01)
    assert not trips and not wd.tripped.is_set()
    assert _until(lambda: wd.tripped.is_set())
    cycle.alive()
    assert _until(lambda: not wd.tripped.is_set()), "publishing again re-arms it"
    assert len(trips) == 1


def test_before_the_first_sign_of_life_it_waits(rig):
    wd, cycle, trips = rig(FakeOffLine(), deadline_s=0.05)
    cycle.t = None
    time.sleep(0.2)
    assert not trips and wd.ready


def test_a_write_in_flight_at_the_trip_is_overwritten_after_settle(rig):
    line = FakeOffLine()
    wd, cycle, trips = rig(line, deadline_s=0.05, settle_s=0.05)
    assert _until(lambda: len(line.safe_offs) >= 3)  # connect, the trip, and once more after settle_s
    assert line.safe_offs[2] - line.safe_offs[1] >= 0.05


def test_off_now_goes_out_in_the_callers_thread_and_the_watchdog_confirms_it(rig):
    line = FakeOffLine()
    wd, cycle, trips = rig(line, deadline_s=10.0)
    confirmed = len(line.safe_offs)
    seen = {}

    def caller() -> None:
        seen["sent"] = wd.off_now("center: correlation_low")
        seen["thread"] = threading.current_thread().name

    t = threading.Thread(target=caller, name="caller")
    t.start()
    t.join()
    assert seen["sent"] and line.trips[-1][1] == "center: correlation_low"
    assert _until(lambda: wd.fast_offs and len(line.safe_offs) > confirmed)
    assert wd.fast_offs[-1][1] == "center: correlation_low" and not wd.off_pending


def test_request_off_latches_through_the_loop_and_holds_power_writes_until_then(rig):
    latched: list[str] = []
    line = FakeOffLine()
    wd, cycle, trips = rig(line, deadline_s=10.0, on_fast_off=latched.append)
    wd.request_off("axis:X: EMCY 0x2310")
    assert wd.off_pending, "the cycle must write no power until the loop latched it"
    assert line.trips[-1][1] == "axis:X: EMCY 0x2310"
    assert _until(lambda: latched == ["axis:X: EMCY 0x2310"])
    wd.offs_latched += 1  # what the service's on_fast_off does in the main loop
    assert not wd.off_pending


def test_a_check_that_fires_turns_power_off_once_until_it_clears(rig):
    latched: list[str] = []
    overdue = {"why": None}
    line = FakeOffLine()
    wd, cycle, trips = rig(line, deadline_s=10.0, on_fast_off=latched.append)
    wd.checks.append(lambda now: overdue["why"])
    overdue["why"] = "axis:Y: heartbeat 150 ms overdue"
    assert _until(lambda: latched)
    time.sleep(0.05)
    assert latched == ["axis:Y: heartbeat 150 ms overdue"], "once, not at every poll"
    overdue["why"] = None
    time.sleep(0.02)
    overdue["why"] = "axis:Y: heartbeat 200 ms overdue"
    assert _until(lambda: len(latched) == 2)


def test_without_its_line_it_is_not_ready_and_remakes_it_only_for_a_healthy_main_output(rig):
    line = FakeOffLine()
    main = {"epoch": 0}
    wd, cycle, trips = rig(line, deadline_s=10.0, output_epoch=lambda: main["epoch"], retry_s=5.0)
    assert wd.ready
    line.fail_safe_off = True
    main["epoch"] = None  # the main output sees the module refuse writes too
    wd.off_now("stop")  # the trip goes out; the confirming safe off fails and drops the line
    assert _until(lambda: not line.connected)
    assert not wd.ready
    connects = line.connects
    for _ in range(20):
        cycle.alive()
        time.sleep(0.01)
    assert line.connects == connects and not wd.ready, "it fed a module that refuses writes"
    line.fail_safe_off = False
    main["epoch"] = 1  # reconnected and verified: remade at once, not at the next retry
    for _ in range(100):
        cycle.alive()
        if wd.ready:
            break
        time.sleep(0.01)
    assert wd.ready and line.connects == connects + 1


def test_a_line_that_cannot_connect_stops_the_start_with_the_reason():
    line = FakeOffLine()
    line.fail_connect = "connection refused"
    wd = CycleWatchdog(lambda: None, lambda: line, 0.1, lambda _: None)
    with pytest.raises(RuntimeError, match="cannot reach the power output: offline:fake: connection refused"):
        wd.start()
    wd.stop()
    assert not wd.ready


def test_without_a_line_of_its_own_a_trip_asks_the_caller(rig):
    wd, cycle, trips = rig(None, deadline_s=0.05)
    assert wd.ready and not wd.off_now("x")  # no line: the caller's own write is the off path
    assert _until(lambda: bool(trips))
    assert wd.tripped.is_set()


def test_stop_before_start_is_harmless():
    wd = CycleWatchdog(lambda: None, None, 0.1, lambda _: None)
    wd.stop()
    assert not wd.ready
