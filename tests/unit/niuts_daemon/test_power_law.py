"""The predicted-error power law: power only while the error predicted over the interval the
power acts in, plus its measured uncertainty, is within the limit."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon.config import parse_config
from niuts_daemon.errors import ConfigError
from niuts_daemon.power_law import PredictedErrorLaw, TargetMotion, acting_error_mm, focus_path_mm, ramp
from niuts_daemon.stages import TargetEstimate
from tests.paths import DEFAULT_CONFIG

P = 1 / 30  # frame period, s
LIMIT = 1.5


def est(e, planes=None) -> TargetEstimate:
    e = None if e is None else np.asarray(e, float)
    n = None if e is None else float(np.linalg.norm(e))
    return TargetEstimate(
        e is not None, e, e, np.zeros(3), 0.0, 0.9, plane_errors_mm=(n, n) if planes is None else planes
    )


def feed(law: PredictedErrorLaw, errors, t0: float = 0.0, latency: float = 0.02) -> float:
    """Cycles with these error vectors, each written ``latency`` after its capture; the last time."""
    t = t0
    for k, e in enumerate(errors):
        t = t0 + k * P
        law.observe(t, None if e is None else np.asarray(e, float))
        law.wrote(t + latency, t)
    return t


def test_no_power_until_the_uncertainty_is_measured():
    law = PredictedErrorLaw(LIMIT, P, min_samples=30)
    feed(law, [[0.1, 0, 0]] * 10)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0
    feed(law, [[0.1, 0, 0]] * 40, t0=10 * P)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.5


def test_the_horizon_is_the_frames_age_and_the_interval_the_power_acts_in():
    law = PredictedErrorLaw(LIMIT, P)
    feed(law, [[0.1, 0, 0]] * 60, latency=0.02)
    assert law.horizon_s() == pytest.approx(0.02 + P, abs=1e-6)
    assert law.frames_back() == 2


def test_the_interval_is_how_long_a_write_stayed_in_force_not_the_gap_to_the_next():
    """Rare long gaps between writes set the p99 of the write-to-write intervals; but when the
    cycle turned the output off ahead of the next write (late frames: the trip line), the write
    was in force only until that off, and that is the interval the power acted in."""

    def gappy(law: PredictedErrorLaw, off_after: float | None) -> None:
        t = 0.0
        for k in range(200):
            gap = k % 40 == 39  # one write in 40 comes 200 ms after the last
            if gap and off_after is not None:
                law.ended(t + 0.02 + off_after)  # the stale-frame off, 47 ms after the write
            t += 0.2 if gap else P
            law.observe(t, np.array([0.1, 0, 0]))
            law.wrote(t + 0.02, t)

    free, ended = PredictedErrorLaw(LIMIT, P), PredictedErrorLaw(LIMIT, P)
    gappy(free, None)
    gappy(ended, 0.047)
    assert free.horizon_s() > 0.02 + 0.15  # the p99 of the intervals is a gap's
    assert ended.horizon_s() == pytest.approx(0.02 + 0.047, abs=2e-3)
    assert ended.frames_back() < free.frames_back()
    ended.ended(ended._last_write + 0.01)
    ended.ended(ended._last_write + 0.5)  # a second off ends nothing: the write had already ended
    assert max(ended._intervals) == pytest.approx(0.047, abs=1e-6)


def test_a_restarted_loop_is_judged_on_its_own_moves_not_the_stopped_one_s():
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.25, min_samples=30)
    t = feed(law, [[0.1 + (20.0 * k * P if 20 <= k < 80 else 0.0), 0, 0] for k in range(120)])  # axes stopped, 20 mm/s
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0  # the stop's moves hold the bound up
    law.restart()
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0  # nothing measured of the restarted loop yet
    feed(law, [[0.1, 0, 0]] * 40, t0=t + P)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.5


def test_a_restarted_loop_waits_for_moves_over_a_breath_not_only_for_their_number():
    """Restarted in the breath's rest, 30 moves (1 s at 30 frames/s) are the rest's small ones:
    the quantile would not have seen the fast phase. With min_span_s the law waits that long."""
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.25, min_samples=30, min_span_s=4.0)
    t = feed(law, [[0.1, 0, 0]] * 60)  # 2 s: enough moves, not enough time
    assert law.uncertainty_mm() is None and law.level(0.5, est([0.1, 0, 0])) == 0.0
    t = feed(law, [[0.1, 0, 0]] * 70, t0=t + P)  # 4.3 s in all
    assert law.level(0.5, est([0.1, 0, 0])) == 0.5
    law.restart()
    t = feed(law, [[0.1, 0, 0]] * 60, t0=t + P)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0  # the span counts again from the restart
    feed(law, [[0.1, 0, 0]] * 70, t0=t + P)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.5
    with pytest.raises(ValueError):
        PredictedErrorLaw(LIMIT, P, min_span_s=float("nan"))


def test_an_acknowledged_fault_keeps_the_moves_measured_before_it_and_drops_the_stopped_loops():
    """A fault at 6 s: the axes stop, the target breathes on (moves of 20 mm/s). Acknowledged,
    the loop as it ran up to the fault is still this loop: its moves (a breath's worth) are
    kept and the stopped loop's are dropped, so power comes back after min_fresh moves, not a
    whole new span; kept none (following starts), the span is waited for again."""
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.25, min_samples=30, min_span_s=4.0)
    t = feed(law, [[0.1, 0, 0]] * 180)  # 6 s of the loop following well
    t_fault = t + P
    t = feed(law, [[0.1 + 20.0 * k * P, 0, 0] for k in range(60)], t0=t_fault)  # the stopped loop
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0
    law.restart(keep_before=t_fault)
    assert law.uncertainty_mm() is None  # nothing of the restarted loop yet
    t = feed(law, [[0.1, 0, 0]] * (law.min_fresh + 3), t0=t + P)  # its first frames (2 go to the horizon)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.5  # the kept breath and the fresh moves: power
    assert law.bound_mm(est([0.1, 0, 0])) < 0.5  # the stopped loop's 20 mm/s moves are not in it
    law.restart()  # following starts again: nothing kept
    feed(law, [[0.1, 0, 0]] * 40, t0=t + P)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0  # 40 moves, 1.3 s: short of the span


def test_a_tracking_loss_is_not_counted_in_the_span_it_did_not_watch():
    """1.3 s of moves at rest, a 4 s loss, then tracking again: the 4 s were not watched, so
    the span is still short of a breath and the law gives nothing (found by a review)."""
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.25, min_samples=30, min_span_s=4.0)
    t = feed(law, [[0.1, 0, 0]] * 40)
    t = feed(law, [None] * 120, t0=t + P)
    t = feed(law, [[0.1, 0, 0]] * 10, t0=t + P)
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0
    t = feed(law, [[0.1, 0, 0]] * 30, t0=t + 5.0)  # a jump of the capture clock: not watched either
    assert law.level(0.5, est([0.1, 0, 0])) == 0.0
    feed(law, [[0.1, 0, 0]] * 90, t0=t + P)  # 4 s watched in all
    assert law.level(0.5, est([0.1, 0, 0])) == 0.5


def test_a_steady_small_error_gets_full_power_and_a_large_one_none():
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.25)
    feed(law, [[0.2, 0.0, 0.0]] * 60)
    assert law.bound_mm(est([0.2, 0, 0])) == pytest.approx(0.2 + 0.25, abs=1e-9)  # no motion: error plus margin
    assert law.level(0.5, est([0.2, 0, 0])) == 0.5
    law2 = PredictedErrorLaw(LIMIT, P)
    feed(law2, [[1.3, 0.0, 0.0]] * 60)
    assert law2.level(0.5, est([1.3, 0, 0])) == 0.0


def test_an_error_that_moves_fast_widens_the_bound_by_its_motion_over_the_horizon():
    # the error swings 1 mm/s back and forth: over the horizon it moves that much, and the bound knows
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.0, min_samples=10)
    errs = [[0.2 + 0.3 * np.sin(2 * np.pi * k * P / 0.6), 0, 0] for k in range(120)]
    feed(law, errs)
    assert law.frames_back() == 2  # 20 ms of age and one period; 3 until the intervals were measured

    def swing(m):
        return max(
            abs(0.3 * (np.sin(2 * np.pi * (k + m) * P / 0.6) - np.sin(2 * np.pi * k * P / 0.6))) for k in range(60)
        )

    assert 0.9 * swing(2) <= law.uncertainty_mm() <= 1.1 * swing(3)
    assert law.bound_mm(est([0.2, 0, 0])) == pytest.approx(0.2 + law.uncertainty_mm())


def test_the_adaptive_uncertainty_covers_the_next_move_and_shrinks_at_rest():
    """A breath-like error (fast swings, then rest) with tracking noise: the adaptive
    uncertainty at a cycle covers how far the error really moves over the next horizon in
    at least 97 % of cycles, and is smaller at rest than mid-swing."""
    rng = np.random.default_rng(1)
    law = PredictedErrorLaw(LIMIT, P, confidence=0.99, model_margin_mm=0.0, adaptive=True)

    def e_true(k):
        ph = (k * P) % 4.0
        return np.array([2.0 * np.sin(np.pi * ph / 0.8) ** 2 if ph < 0.8 else 0.0, 0.0, 0.0])

    us, moves, rest, swing = [], [], [], []
    n = 1200
    for k in range(n):
        t = k * P
        law.observe(t, e_true(k) + rng.normal(0, 0.03, 3))
        law.wrote(t + 0.02, t)
        u = law.uncertainty_mm()
        if k > 300 and k < n - 5 and u is not None:
            m = law.frames_back()
            us.append(u)
            moves.append(float(np.linalg.norm(e_true(k + m) - e_true(k))))
            ph = (k * P) % 4.0
            if ph > 2.0:
                rest.append(u)
            elif 0.2 < ph < 0.6:
                swing.append(u)
    covered = np.mean(np.asarray(moves) <= np.asarray(us))
    assert covered >= 0.97
    assert np.median(rest) < 0.6 * np.median(swing)


def test_jitter_is_measured_and_widens_the_bound():
    rng = np.random.default_rng(0)
    calm, noisy = PredictedErrorLaw(LIMIT, P), PredictedErrorLaw(LIMIT, P)
    feed(calm, [[0.3, 0, 0]] * 200)
    feed(noisy, [[0.3 + rng.normal(0, 0.1), rng.normal(0, 0.1), 0] for _ in range(200)])
    assert noisy.uncertainty_mm() > 0.2 > calm.uncertainty_mm()
    assert noisy.bound_mm(est([0.3, 0, 0])) > calm.bound_mm(est([0.3, 0, 0])) + 0.2


def test_a_gap_waits_for_a_horizon_of_estimates():
    law = PredictedErrorLaw(LIMIT, P)
    t = feed(law, [[0.1, 0, 0]] * 60)
    law.observe(t + P, None)  # lost
    m = law.frames_back()
    for k in range(m):
        law.observe(t + (2 + k) * P, np.array([0.1, 0, 0]))
        assert law.bound_mm(est([0.1, 0, 0])) is None
    law.observe(t + (2 + m) * P, np.array([0.1, 0, 0]))
    assert law.bound_mm(est([0.1, 0, 0])) is not None
    law.observe(t + 30 * P, np.array([0.1, 0, 0]))  # frames stopped for a second: a gap too
    assert law.bound_mm(est([0.1, 0, 0])) is None


def test_a_plane_that_sees_more_counts_against_power():
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.25)
    feed(law, [[0.2, 0, 0]] * 60)
    assert law.level(0.5, est([0.2, 0, 0], planes=(0.2, 1.3))) == 0.0
    assert law.level(0.5, est([0.2, 0, 0], planes=(0.2, None))) == 0.0  # a plane without a view


def test_the_early_screen_limit_implies_zero_power():
    law = PredictedErrorLaw(LIMIT, P, model_margin_mm=0.3)
    feed(law, [[0.1, 0, 0]] * 60)
    s = law.screen_limit_mm
    assert law.level(0.5, est([0.1, 0, 0], planes=(0.1, s))) == 0.0


def test_bad_plans_and_settings_are_refused_with_the_reason():
    law = PredictedErrorLaw(LIMIT, P)
    for bad in (1.5, -0.1, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="outside the calibrated range"):
            law.level(bad, est([0.1, 0, 0]))
    with pytest.raises(ValueError, match="confidence"):
        PredictedErrorLaw(LIMIT, P, confidence=1.0)
    with pytest.raises(ValueError, match="leaves nothing"):
        PredictedErrorLaw(LIMIT, P, model_margin_mm=1.5)


def test_the_config_selects_it_and_validates_its_margin():
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["target"].update(power_law="predicted", confidence=0.995, model_margin_mm=0.3)
    cfg = parse_config(d)
    assert cfg.target.power_law == "predicted" and cfg.target.confidence == 0.995
    d["target"]["model_margin_mm"] = 1.6
    with pytest.raises(ConfigError, match="model_margin_mm"):
        parse_config(d)


def test_ramp_is_the_papers_law_on_the_bound():
    assert ramp(0.5, 0.5, 1.5) == 0.5
    assert ramp(0.5, 1.125, 1.5) == pytest.approx(0.25)
    assert ramp(0.5, 1.5, 1.5) == 0.0 and ramp(0.5, None, 1.5) == 0.0 and ramp(0.5, math.nan, 1.5) == 0.0


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(st.none(), st.tuples(*[st.floats(-3, 3, allow_nan=False)] * 3).map(list)),
        min_size=1,
        max_size=80,
    ),
    st.floats(0.0, 0.2),
)
def test_power_only_while_the_bound_is_under_the_limit(errors, latency):
    """Whatever the history: a level above zero means the measured error, every plane's view,
    plus the margin, and the bound are all under the limit."""
    law = PredictedErrorLaw(LIMIT, P, min_samples=5)
    for k, e in enumerate(errors):
        t = k * P
        law.observe(t, None if e is None else np.asarray(e, float))
        x = est(e)
        lv = law.level(0.5, x)
        law.wrote(t + latency, t)
        if lv > 0:
            b = law.bound_mm(x)
            assert b is not None and b < LIMIT
            assert x.worst_error_mm is not None and x.worst_error_mm + law.model_margin_mm <= b + 1e-9


# -- the error over the interval the power acts in (either law) ----------------------------------


def test_target_motion_needs_three_trusted_estimates_and_a_gap_starts_it_afresh():
    m = TargetMotion(span_s=3.5 * P)
    m.add(0.0, np.zeros(3))
    m.add(P, np.array([0.4, 0.0, 0.0]))
    assert m.velocity() is None  # one interval: a frame's noise would be taken for motion
    m.add(2 * P, np.array([0.8, 0.0, 0.0]))
    assert np.allclose(m.velocity(), [0.8 / (2 * P), 0, 0])
    m.add(3 * P, None)  # untrusted
    m.add(4 * P, np.array([5.0, 0.0, 0.0]))
    assert m.velocity() is None  # no velocity across the loss
    for k in range(5, 12):
        m.add(k * P, np.array([5.0 + 0.1 * (k - 4), 0.0, 0.0]))
    assert np.allclose(m.velocity(), [0.1 / P, 0, 0])  # only the last 3.5 periods count


def test_target_motion_still_measures_when_a_loaded_cycle_takes_every_other_frame():
    """Two periods between trusted estimates: three are never within 3.5 periods, but they are
    within twice that, so a target at rest still has its (zero) velocity and power its bound."""
    m = TargetMotion(span_s=3.5 * P, min_samples=3)
    for k in range(0, 12, 2):
        m.add(k * P, np.array([0.5 * k * P, 0.0, 0.0]))
    assert np.allclose(m.velocity(), [0.5, 0, 0])  # over the last 6 periods: three estimates
    m = TargetMotion(span_s=3.5 * P, min_samples=3)
    for k in range(0, 12, 4):  # every fourth frame: three estimates span 8 periods, more than twice the span
        m.add(k * P, np.zeros(3))
    assert m.velocity() is None


def test_the_acting_error_sees_a_focus_turning_back_while_the_tissue_moves_on():
    """The trace from a 30 frames/s treatment run: the frame said 0.32 mm, the focus was truly
    0.85-1.58 mm off while the power was on. The target moved +x at 14.5 mm/s, captured 41 ms
    before the write; the focus at -3.30 now, the setpoint sending it back to -3.50."""
    target, v = np.array([-3.41, 0.0, 0.0]), np.array([14.5, 0, 0])
    t_w, t_e = 0.041, 0.041 + 0.047
    ts = np.linspace(t_w, t_e, 6)
    path = target + ts[:, None] * v
    e = acting_error_mm(path, focus_path_mm(ts, np.array([-3.30, 0, 0]), t_w, np.array([-3.50, 0, 0]), 0.033))
    assert e == pytest.approx(-3.41 + 14.5 * 0.088 + 3.50, abs=1e-9)  # at the end: 1.37 mm
    assert e + 0.5 > 1.5  # with its 0.5 mm model margin, past the stone's limit: no power
    # the same frame with the focus following the tissue: small
    e = acting_error_mm(path, focus_path_mm(ts, np.array([-2.8, 0, 0]), t_w, np.array([-2.15, 0, 0]), 0.047))
    assert e < 0.1


def test_the_focus_path_reaches_the_setpoint_over_the_drives_period_and_holds_it():
    f0, f1 = np.array([0.0, 0.0, 60.0]), np.array([1.0, -2.0, 60.0])
    ts = np.array([0.9, 1.0, 1.05, 1.1, 1.5])
    got = focus_path_mm(ts, f0, 1.0, f1, 0.1)
    assert np.allclose(got[0], f0) and np.allclose(got[1], f0)  # not before the write
    assert np.allclose(got[2], (f0 + f1) / 2)  # half-way through the period
    assert np.allclose(got[3], f1) and np.allclose(got[4], f1)  # there, and held (no later write)


def test_a_focus_lagging_a_target_that_accelerates_out_of_the_pause_is_seen_before_the_frame_shows_it():
    """The untuned patient of the end-to-end test (20 mm breathing): the tissue accelerating out
    of the breath's pause while the setpoint lags it. The frame (40 ms old at the write) shows
    0.5 mm; along the target's path, by the stale-frame off 90 ms later, the focus is over 1 mm off."""
    a = np.array([120.0, 0.0, 0.0])  # mm/s^2 out of the pause, from 5 mm/s at capture
    t_w, t_e = 0.040, 0.130
    ts = np.linspace(t_w, t_e, 6)
    path = np.array([0.6, 0, 0]) + ts[:, None] * np.array([5.0, 0, 0]) + 0.5 * ts[:, None] ** 2 * a
    focus_now, setpoint = np.array([0.1, 0, 0]), np.array([0.6, 0, 0])  # the command behind the tissue
    e = acting_error_mm(path, focus_path_mm(ts, focus_now, t_w, setpoint, 0.067))
    assert e == pytest.approx(np.linalg.norm(path[-1] - setpoint), abs=1e-9)
    assert e + 0.5 > 1.5  # with the model margin: no power


@given(
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
    st.lists(st.floats(-40, 40), min_size=3, max_size=3),
    st.floats(0.0, 0.1),
    st.floats(0.001, 0.1),
)
@settings(max_examples=200, deadline=None)
def test_the_acting_error_is_the_largest_sampled_error_and_exact_for_straight_motion(p, v, dt_write, reach):
    """Target on a straight line, the focus reaching its setpoint over ``reach``: the error is
    linear in time on each piece, so its largest norm over the samples is at the write, the
    setpoint's reach or the end, and the function returns the largest of those."""
    p, v = np.asarray(p), np.asarray(v)
    focus0, focus1 = np.array([1.0, -2.0, 60.0]), np.array([1.5, -2.0, 60.2])
    t_w = dt_write
    ts = np.array([t_w, t_w + reach, t_w + 0.1])
    got = acting_error_mm(p + ts[:, None] * v, focus_path_mm(ts, focus0, t_w, focus1, reach))
    want = max(
        np.linalg.norm(p + v * t_w - focus0),
        np.linalg.norm(p + v * (t_w + reach) - focus1),
        np.linalg.norm(p + v * (t_w + 0.1) - focus1),
    )
    assert got == pytest.approx(want, rel=1e-9, abs=1e-9)
