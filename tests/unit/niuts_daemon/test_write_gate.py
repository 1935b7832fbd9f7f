"""The power write's gate (niuts_daemon.write_gate): a verdict that allowed power is written
only while nothing since forbids it; every reason that forbids it is named."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from niuts_daemon.write_gate import SinceVerdict, held, is_on
from safety.interlocks import Verdict

CLEAR = SinceVerdict((), False, False, True, True, (), True)

since = st.builds(
    SinceVerdict,
    cuts=st.lists(st.sampled_from(["drive_fault", "deadline_miss", "power_output"]), max_size=3).map(tuple),
    watchdog_tripped=st.booleans(),
    off_pending=st.booleans(),
    guard_ready=st.booleans(),
    irradiating=st.booleans(),
    faults=st.lists(st.sampled_from(["focus_fault", "drive_fault"]), max_size=2).map(tuple),
    devices_active=st.booleans(),
)


@given(since, st.floats(0.01, 1.0))
def test_power_is_written_only_while_nothing_since_the_verdict_forbids_it(now: SinceVerdict, level: float):
    on = Verdict(level, True, ())
    out = held(on, now)
    clear = (
        not now.cuts
        and not now.watchdog_tripped
        and not now.off_pending
        and now.guard_ready
        and now.irradiating
        and not now.faults
        and now.devices_active
    )
    if clear:
        assert out is on
    else:
        assert not is_on(out) and out.reasons and set(now.cuts) <= set(out.reasons)


@given(since)
def test_an_off_verdict_is_written_as_it_is(now: SinceVerdict):
    off = Verdict(0.0, False, ("not_irradiating",))
    assert held(off, now) is off


def test_each_reason_is_named_as_the_interlocks_name_theirs():
    on = Verdict(0.5, True, ())
    assert held(on, CLEAR) is on
    w = SinceVerdict(("drive_fault",), True, True, False, False, ("drive_fault",), False)
    assert held(on, w).reasons == (
        "cycle_watchdog",
        "fast_off_pending",
        "guard_not_ready",
        "drive_fault",
        "fault_latched",
        "drive_not_ok",
    )
    assert held(on, SinceVerdict((), False, False, True, False, (), True)).reasons == ("not_irradiating",)
