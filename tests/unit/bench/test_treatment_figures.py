"""The treatment benchmark's figures on hand-made room records with known answers."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from tests.paths import REPO

_spec = importlib.util.spec_from_file_location("treatment_figures", REPO / "bench" / "treatment_figures.py")
tf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tf)

FULL = 32767


def _log(*changes):
    return [{"t": t, "level": lv, "enable": en, "why": "write"} for t, lv, en in changes]


def test_duty_counts_only_time_on_inside_the_fired_window():
    # on at half scale 1..3 s, off 3..4, on at full scale 4..6; fired 2..5
    log = _log((0.0, 0, False), (1.0, FULL // 2, True), (3.0, 0, False), (4.0, FULL, True), (6.0, 0, False))
    r = tf.duty_and_energy(log, (2.0, 5.0), planned_level=0.5, full_scale=FULL)
    assert r["fired_s"] == pytest.approx(3.0)
    assert r["on_s"] == pytest.approx(2.0)
    assert r["duty"] == pytest.approx(2.0 / 3.0)
    assert r["on_periods"] == 2
    assert r["delivered_level_s"] == pytest.approx((FULL // 2) / FULL * 1.0 + 1.0)
    assert r["planned_level_s"] == pytest.approx(1.5)


def test_enable_without_level_or_level_without_enable_is_off():
    log = _log((0.0, FULL, False), (1.0, 0, True), (2.0, FULL, True))
    r = tf.duty_and_energy(log, (0.0, 4.0), planned_level=1.0, full_scale=FULL)
    assert r["on_s"] == pytest.approx(2.0)


def test_a_level_change_while_on_is_not_a_new_on_period():
    log = _log((0.0, FULL, True), (1.0, FULL // 4, True), (2.0, 0, False))
    r = tf.duty_and_energy(log, (0.0, 3.0), planned_level=1.0, full_scale=FULL)
    assert r["on_periods"] == 1
    assert r["delivered_level_s"] == pytest.approx(1.0 + (FULL // 4) / FULL)


def test_an_empty_window_is_refused():
    with pytest.raises(ValueError, match="empty fired window"):
        tf.duty_and_energy(_log((0.0, FULL, True)), (3.0, 3.0), planned_level=0.5)


def _truth(rows):
    return [{"t": t, "target": list(tg), "focus": list(fc), "level": lv, "enable": en} for t, tg, fc, lv, en in rows]


def test_true_error_is_judged_against_the_tracked_tissue_not_the_rooms_target():
    # at the clip's start (t = 0) the focus was 2 mm above the room's target: that tissue is tracked
    truth = _truth(
        [
            (0.0, (0, 0, 0), (0, 0, 2), 0, False),
            (1.0, (1, 0, 0), (1, 0, 2), FULL, True),  # on the tissue: 0 mm
            (2.0, (2, 0, 0), (2, 0.5, 2), FULL, True),  # 0.5 mm off, on
            (3.0, (3, 0, 0), (3, 3, 2), 0, False),  # 3 mm off, power off
        ]
    )
    shift = tf.tissue_shift(truth, reference_t=0.01)
    np.testing.assert_allclose(shift, [0, 0, 2])
    errs, on = tf.true_errors(truth, shift, (0.5, 3.5))
    np.testing.assert_allclose(errs, [0.0, 0.5, 3.0])
    assert on.tolist() == [True, True, False]
    assert tf.distribution(errs[on])["max"] == pytest.approx(0.5)


def test_faults_per_minute_and_off_time_per_reason():
    recs = [
        {"event": "power", "t_mono": 0.0, "level": 0.0, "enable": False, "reasons": ["not_irradiating"]},
        {"event": "power", "t_mono": 10.0, "level": 0.5, "enable": True, "reasons": []},
        {"event": "power", "t_mono": 20.0, "level": 0.0, "enable": False, "reasons": ["servo_error: 1.2 mm"]},
        {"event": "fault", "t_mono": 25.0, "kind": "deadline_miss", "detail": ""},
        {"event": "power", "t_mono": 50.0, "level": 0.5, "enable": True, "reasons": []},
        {"event": "fault", "t_mono": 90.0, "kind": "stale_frames", "detail": "outside"},
    ]
    r = tf.faults_and_off_reasons(recs, (5.0, 65.0))
    assert r["faults"] == 1 and r["fault_kinds"] == {"deadline_miss": 1}
    assert r["faults_per_min"] == pytest.approx(1.0)
    assert r["off_s_by_reason"] == {"servo_error": pytest.approx(30.0), "not_irradiating": pytest.approx(5.0)}


def test_off_time_per_reason_and_cause_from_every_cycles_verdict():
    """Power off from the start (no record line: the record's first state is off), the power
    law's reason changing while it stays off, then a fault: each cycle counts, the causes add up
    to the off time, and a latched fault is the cause however the verdict orders its reasons, as
    a lost target is of the power law's zero."""
    cycles = {
        "t": np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
        "power_enable": np.array([0, 0, 1, 1, 0, 0, 0]),
        "power_level": np.array([0.0, 0.0, 0.5, 0.5, 0.0, 0.0, 0.0]),
    }
    verdicts = [
        "error_bound_unknown",
        "error_bound_over_limit,servo_error_over_limit",
        "",
        "",
        "not_irradiating,no_power_requested,fault_latched",
        "not_irradiating,no_power_requested",
        "error_bound_unknown,tracking_not_trusted: lost",
    ]
    r = tf.off_reasons_from_cycles(cycles, verdicts, (0.5, 6.5))
    assert r["off_s"] == pytest.approx(0.5 + 1 + 1 + 1 + 0.5)
    assert r["off_s_by_cause"] == {
        "fault_latched": pytest.approx(1.0),
        "not_irradiating": pytest.approx(1.0),
        "error_bound_unknown": pytest.approx(0.5),
        "servo_error_over_limit": pytest.approx(1.0),  # the law's bound is over because the error is
        "tracking_not_trusted": pytest.approx(0.5),
    }
    assert sum(r["off_s_by_cause"].values()) == pytest.approx(r["off_s"])
    assert r["off_s_by_reason"]["no_power_requested"] == pytest.approx(2.0)
    assert r["off_s_by_reason"]["servo_error_over_limit"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="verdicts and"):
        tf.off_reasons_from_cycles(cycles, verdicts[:3], (0.0, 1.0))
    unnamed = tf.off_reasons_from_cycles(cycles, [], (0.5, 6.5))  # an older session file
    assert unnamed["off_s_by_cause"] == {"(no verdict recorded)": pytest.approx(r["off_s"])}
    assert tf.off_reasons_from_cycles({}, [], (0.0, 1.0))["off_s"] == 0.0


def test_estimate_against_the_truth_of_the_frame_it_was_made_from():
    truth = _truth([(0.0, (0, 0, 0), (0, 0, 0), 0, False), (1.0, (0, 0, 0), (1, 0, 0), 0, False)])
    cycles = {"t": np.array([0.02, 1.02, 1.5]), "servo_error_mm": np.array([0.1, 0.7, 0.2])}
    r = tf.estimate_vs_truth(cycles, truth, np.zeros(3), (0.0, 2.0), max_age_s=0.1)
    assert r["abs_diff_mm"]["n"] == 2  # the cycle at 1.5 s is too far from any frame
    assert r["abs_diff_mm"]["max"] == pytest.approx(0.3)
    assert r["under_mm"]["max"] == pytest.approx(0.3)  # 1.0 true, 0.7 estimated


def test_the_stage_profile_says_which_stage_held_the_late_cycles_up():
    n = 10
    cycles = {
        "t": np.arange(n, dtype=float),
        "cycle_ms": np.array([10.0] * 8 + [40.0, 30.0]),
        "stage_acquire_ms": np.full(n, 20.0),
        "stage_track_ms": np.array([6.0] * 8 + [30.0, 6.0]),
        "cpu_track_ms": np.array([6.0] * 8 + [8.0, 6.0]),  # the 9th: descheduled in tracking
        "stage_write_ms": np.array([3.0] * 8 + [3.0, 20.0]),
        "cpu_write_ms": np.array([1.0] * 8 + [1.0, 19.0]),  # the 10th: the write itself worked
    }
    p = tf.stage_profile(cycles, (0.0, 9.0), 25.0)
    assert p["cycles"] == 10 and p["late"]["n"] == 2
    assert p["stages"]["track"]["wall_ms"]["median"] == 6.0 and p["stages"]["track"]["cpu_ms"]["max"] == 8.0
    assert "cpu_ms" not in p["stages"]["acquire"]
    assert p["late"]["held_up_in"] == {"track": 1, "write": 1}
    assert p["late"]["cpu_ms"]["max"] == 25.0 and p["late"]["not_running_ms"]["max"] == 31.0
    assert tf.stage_profile(cycles, (100.0, 200.0), 25.0)["late"]["n"] == 0
    assert tf.stage_profile({"t": [1.0], "cycle_ms": [1.0]}, (0.0, 2.0), 25.0) == {}  # an older recording


def test_cpu_shares_per_process_over_the_window(monkeypatch):
    monkeypatch.setattr(tf.os, "sysconf", lambda name: 100)
    before = {"daemon": 100, "room": 50}
    after = {"daemon": 300, "room": 60, "room:spawned worker": 1}
    shares = tf.cpu_shares(before, after, 4.0)
    assert list(shares) == ["daemon", "room", "total"]  # under 0.5 % left out, largest first
    assert shares["daemon"] == 50.0 and shares["room"] == 2.5 and shares["total"] == 52.8
    import os

    me = tf.cpu_snapshot({"me": os.getpid()})
    assert me["me"] > 0  # this very process, from /proc


def test_every_reason_the_power_stage_gives_yields_to_the_reason_it_follows_from():
    cycles = {"t": np.array([0.0, 1.0]), "power_enable": np.zeros(2), "power_level": np.zeros(2)}
    for reason in tf.POWER_STAGE_REASONS:
        r = tf.off_reasons_from_cycles(cycles, [f"{reason},tracking_not_trusted"] * 2, (0.0, 2.0))
        assert r["off_s_by_cause"] == {"tracking_not_trusted": pytest.approx(2.0)}, reason
    assert "servo_error_unknown" in tf.POWER_STAGE_REASONS  # the margin law's, for an unknown error
