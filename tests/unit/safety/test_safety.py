"""Interlocks and the operator state machine."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from safety.interlocks import InterlockInputs, evaluate
from safety.supervisor import Mode, Supervisor

GOOD = dict(
    irradiating=True,
    requested_level=0.5,
    planes_trusted=(True, True),
    min_correlation=0.9,
    correlation_threshold=0.6,
    servo_error_mm=0.4,
    error_limit_mm=1.5,
    frames_fresh=True,
    last_deadline_met=True,
    drives_ok=True,
    off_path_ready=True,
    latched_faults=(),
    drives_in_doubt=False,
)


def conditions_hold(i: InterlockInputs) -> bool:
    """Every condition, restated independently of evaluate()."""
    return (
        i.irradiating
        and math.isfinite(i.requested_level)
        and 0 < i.requested_level <= 1
        and len(i.planes_trusted) > 0
        and all(i.planes_trusted)
        and math.isfinite(i.min_correlation)
        and i.min_correlation >= i.correlation_threshold
        and i.servo_error_mm is not None
        and math.isfinite(i.servo_error_mm)
        and i.servo_error_mm <= i.error_limit_mm
        and i.frames_fresh
        and i.last_deadline_met
        and i.drives_ok
        and i.off_path_ready
        and not i.latched_faults
        and not i.drives_in_doubt
    )


def test_all_good_allows_the_requested_level():
    v = evaluate(InterlockInputs(**GOOD))
    assert v.allowed and v.level == 0.5 and v.enable


def test_no_power_from_the_power_stage_is_named_by_its_reasons():
    none_asked = evaluate(InterlockInputs(**{**GOOD, "requested_level": 0.0}))
    assert none_asked.reasons == ("no_power_requested",) and not none_asked.enable
    law = evaluate(InterlockInputs(**{**GOOD, "requested_level": 0.0, "withheld": ("error_bound_unknown",)}))
    assert law.reasons == ("error_bound_unknown",) and law.level == 0.0 and not law.enable
    # a reason for no power beside a level is a contradiction between stages: no power
    both = evaluate(InterlockInputs(**{**GOOD, "withheld": ("error_bound_unknown",)}))
    assert both.reasons == ("error_bound_unknown",) and not both.enable and both.level == 0.0


floats = st.floats(allow_nan=True, allow_infinity=True)


@given(
    irradiating=st.booleans(),
    level=floats,
    trusted=st.lists(st.booleans(), max_size=2),
    corr=floats,
    err=st.one_of(st.none(), floats),
    fresh=st.booleans(),
    met=st.booleans(),
    drives=st.booleans(),
    wd=st.booleans(),
    faults=st.lists(st.sampled_from(["stale_frames", "drive_fault"]), max_size=2),
    doubt=st.booleans(),
)
def test_power_is_on_only_when_every_condition_holds(
    irradiating, level, trusted, corr, err, fresh, met, drives, wd, faults, doubt
):
    i = InterlockInputs(
        irradiating, level, tuple(trusted), corr, 0.6, err, 1.5, fresh, met, drives, wd, tuple(faults), doubt
    )
    v = evaluate(i)
    if conditions_hold(i):
        assert v.level == level and v.enable and not v.reasons
    else:
        assert v.level == 0.0 and not v.enable and v.reasons


def test_every_failed_condition_is_named():
    v = evaluate(
        InterlockInputs(
            **{
                **GOOD,
                "frames_fresh": False,
                "drives_ok": False,
                "servo_error_mm": 1.6,
                "off_path_ready": False,
                "drives_in_doubt": True,
            }
        )
    )
    assert set(v.reasons) == {
        "frames_stale",
        "drive_not_ok",
        "servo_error_over_limit",
        "watchdog_not_ready",
        "drive_reply_late",
    }


class SupervisorMachine(RuleBasedStateMachine):
    """No sequence of operator actions and faults irradiates with a fault latched, or
    irradiates without arm-then-fire, or re-energises on acknowledge."""

    def __init__(self):
        super().__init__()
        self.s = Supervisor(arm_timeout_s=5.0)
        self.now = 0.0
        self.fired_since_arm = False

    @rule(dt=st.floats(0, 10))
    def time_passes(self, dt):
        self.now += dt
        self.s.tick(self.now)

    @rule()
    def arm(self):
        ok, _ = self.s.arm(self.now)
        if ok:
            assert self.s.mode is Mode.ARMED

    @rule()
    def fire(self):
        was = self.s.mode
        ok, _ = self.s.fire(self.now)
        assert ok == (was is Mode.ARMED and self.s.mode is Mode.IRRADIATING)

    @rule(kind=st.sampled_from(["stale_frames", "deadline_miss", "drive_fault"]))
    def fault(self, kind):
        self.s.fault(kind)
        assert self.s.mode is Mode.DISARMED

    @rule()
    def acknowledge(self):
        before = self.s.mode
        self.s.acknowledge()
        assert not (before is not Mode.IRRADIATING and self.s.mode is Mode.IRRADIATING)

    @rule()
    def stop(self):
        self.s.stop()
        assert self.s.mode is Mode.DISARMED

    @invariant()
    def never_irradiating_with_a_fault(self):
        assert not (self.s.irradiating and self.s.faults)
        if self.s.faults:
            assert self.s.mode is Mode.DISARMED


TestSupervisor = SupervisorMachine.TestCase


def test_arming_expires_and_fire_is_then_refused():
    s = Supervisor(arm_timeout_s=2.0)
    assert s.arm(0.0)[0]
    ok, why = s.fire(2.5)
    assert not ok and "arm first" in why and s.mode is Mode.DISARMED


def test_faults_latch_until_acknowledged_and_acknowledge_never_energises():
    s = Supervisor()
    s.arm(0.0)
    s.fire(0.1)
    s.fault("stale_frames", "no frame for 70 ms")
    assert s.mode is Mode.DISARMED and not s.irradiating
    ok, why = s.arm(1.0)
    assert not ok and "stale_frames" in why
    assert s.acknowledge() == ["stale_frames"]
    assert s.mode is Mode.DISARMED
    assert s.arm(2.0)[0]


class InterlockMachine(SupervisorMachine):
    """The supervisor's events interleaved with cycles of arbitrary facts: no sequence yields
    power above zero while any condition is false."""

    @rule(
        level=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 0.5, 1.0])),
        trusted=st.lists(st.booleans(), max_size=3),
        corr=st.floats(allow_nan=True),
        err=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
        fresh=st.booleans(),
        met=st.booleans(),
        drives=st.booleans(),
        wd=st.booleans(),
        doubt=st.booleans(),
    )
    def cycle(self, level, trusted, corr, err, fresh, met, drives, wd, doubt):
        i = InterlockInputs(
            self.s.irradiating,
            level,
            tuple(trusted),
            corr,
            0.6,
            err,
            1.5,
            fresh,
            met,
            drives,
            wd,
            tuple(self.s.faults),
            doubt,
        )
        v = evaluate(i)
        if v.level > 0 or v.enable:
            assert self.s.mode is Mode.IRRADIATING and not self.s.faults
            assert 0 < level <= 1 and trusted and all(trusted) and corr >= 0.6
            assert err is not None and err <= 1.5 and fresh and met and drives and wd and not doubt
            assert v.level == level and not v.reasons
        else:
            assert v.level == 0.0 and not v.enable and v.reasons


TestInterlocks = InterlockMachine.TestCase


def test_the_treatment_record_keeps_every_event_and_its_totals(tmp_path):
    import time as _time

    from niuts_daemon.records.treatment import TreatmentRecord, read

    rec = TreatmentRecord(tmp_path, session="s1")
    s = Supervisor(record=rec)
    s.arm(0.0)
    s.fire(0.1)
    rec.power(0.5, True, ())
    _time.sleep(0.05)
    rec.power(0.5, True, ())  # unchanged: not a line, but the time counts
    rec.power(0.0, False, ("servo_error_over_limit",), error_mm=1.7)
    s.fault("drive_fault", "EMCY 0x2310")
    s.acknowledge(who="nurse")
    rec.close("operator stop")
    lines = read(rec.path)
    events = [e["event"] for e in lines]
    assert events[0] == "session_start" and events[-1] == "session_end"
    assert events.count("power") == 2 and "fault" in events and "acknowledge" in events
    assert [e["new"] for e in lines if e["event"] == "mode"] == ["ARMED", "IRRADIATING", "DISARMED"]
    off = [e for e in lines if e["event"] == "power"][1]
    assert off["reasons"] == ["servo_error_over_limit"] and off["error_mm"] == 1.7
    end = lines[-1]
    assert end["why"] == "operator stop" and end["on_periods"] == 1 and end["faults"] == ["drive_fault"]
    assert 0.05 <= end["irradiation_s"] < 0.5 and end["energy_level_s"] == pytest.approx(
        0.5 * end["irradiation_s"], abs=1e-5
    )
    with open(rec.path, "a") as f:  # a power loss mid-write tears the last line: the rest stands
        f.write('{"event": "pow')
    assert read(rec.path) == lines
