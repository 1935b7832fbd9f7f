"""The visual servo's limits and the breathing-pattern prediction."""

from __future__ import annotations

import numpy as np

from niuts_daemon.robot import kinematics
from niuts_daemon.stages import ServoState, TargetEstimate, servo
from niuts_daemon.tracking.forecast import BreathingPredictor
from simroom.patient import Breathing, BreathingParams

KIN = kinematics.build(kinematics.xyz_robot())
VMAX = np.full(3, 45.2)
AMAX = np.full(3, 500.0)


def _est(p):
    p = np.asarray(p, dtype=float)
    return TargetEstimate(True, p, p, np.zeros(3), 0.0, 0.9)


def test_servo_never_exceeds_speed_or_acceleration_and_does_not_overshoot():
    state, dt = ServoState(), 1 / 30
    goal = np.array([20.0, -5.0, 3.0])
    q_prev, v_prev, qs = np.zeros(3), np.zeros(3), []
    limited_seen = False
    for k in range(120):
        state, cmd = servo(state, _est(goal), q_prev, KIN, VMAX, 0.7, dt, True, t=k * dt, amax=AMAX)
        v = (cmd.setpoint - q_prev) / dt
        assert np.all(np.abs(v) <= VMAX + 1e-9)
        assert np.all(np.abs(v - v_prev) <= AMAX * dt + 1e-9)
        limited_seen |= cmd.speed_limited and cmd.lag_mm > 0
        q_prev, v_prev = cmd.setpoint, v
        qs.append(cmd.setpoint.copy())
    qs = np.asarray(qs)
    assert limited_seen  # a 21 mm step is beyond one cycle at 45 mm/s: reported as lag
    np.testing.assert_allclose(qs[-1], goal, atol=0.01)
    assert np.all(qs[:, 0] <= goal[0] + 1e-6) and np.all(qs[:, 1] >= goal[1] - 1e-6)  # no overshoot


def test_servo_forgets_when_not_following_and_restarts_from_the_measured_position():
    state, cmd = servo(ServoState(), _est([5, 0, 0]), np.zeros(3), KIN, VMAX, 0.7, 1 / 30, True, amax=AMAX)
    state, cmd = servo(state, _est([5, 0, 0]), np.zeros(3), KIN, VMAX, 0.7, 1 / 30, False, amax=AMAX)
    assert cmd.setpoint is None and state.setpoint is None and state.joint_velocity is None
    measured = np.array([1.0, 1.0, 1.0])
    state, cmd = servo(state, _est([1.0, 1.0, 1.0]), measured, KIN, VMAX, 0.7, 1 / 30, True, amax=AMAX)
    np.testing.assert_allclose(cmd.setpoint, measured)  # starts from where the robot is, at rest


def test_breathing_forecast_beats_velocity_feed_forward_and_no_prediction():
    b = Breathing(BreathingParams((25.0, 2.5, 10.0), 4.0, 2, 0.1))
    fs, h = 30.0, 0.08
    pr = BreathingPredictor(fs)
    rng = np.random.default_rng(0)
    err = {"pattern": [], "velocity": [], "none": []}
    prev = None
    for k in range(int(60 * fs)):
        t = k / fs
        meas = b.displacement(t) + rng.normal(0, 0.05, 3)
        pr.add(t, meas)
        truth = b.displacement(t + h)
        if t > 10:
            err["pattern"].append(np.linalg.norm(pr.predict(h) - truth))
            err["velocity"].append(np.linalg.norm(meas + (meas - prev) * fs * h - truth))
            err["none"].append(np.linalg.norm(meas - truth))
        prev = meas
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    assert rms["pattern"] < 0.6 * rms["velocity"] < 0.6 * rms["none"], rms
    assert rms["pattern"] < 0.3  # mm, 80 ms ahead at 25 mm peak-to-peak


def test_predictor_restarts_after_a_long_gap():
    pr = BreathingPredictor(30.0, min_pattern_s=1.0)
    for k in range(60):
        pr.add(k / 30, np.array([k * 0.1, 0, 0]))
    assert pr.ready
    pr.add(10.0, np.zeros(3))  # 8 s later: the old pattern says nothing about now
    assert not pr.ready and len(pr.t) == 1


def test_forecasts_from_one_state_share_one_search_and_equal_a_fresh_search():
    """The cycle forecasts several times between two samples (the check, the goal, its velocity,
    the acting error's path): the cached analog costs give what a predictor searching anew gives,
    in any order of horizons, and a new sample invalidates them."""
    b = Breathing(BreathingParams((15.0, 1.5, 6.0), 4.0, 2, 0.1))
    fs = 15.0
    rng = np.random.default_rng(3)
    cached = BreathingPredictor(fs)
    samples = []
    for k in range(int(30 * fs)):
        t = k / fs
        samples.append((t, b.displacement(t) + rng.normal(0, 0.05, 3)))
        cached.add(*samples[-1])
        if k % 37 or not cached.ready:
            continue
        for hs in ([0.05], [0.3, 0.02, 0.1], [0.0], [1.5, 0.5]):
            fresh = BreathingPredictor(fs)
            for s in samples:
                fresh.add(*s)
            np.testing.assert_array_equal(cached.predict_path(np.array(hs)), fresh.predict_path(np.array(hs)))
    first = cached.predict(0.05)
    costs = cached._cache[3] if cached._cache is not None else None
    assert costs, "the first forecast of this state kept its analog costs"
    kept = {k: v.copy() for k, v in costs.items()}
    np.testing.assert_array_equal(cached.predict(0.05), first)
    assert cached._cache is not None and cached._cache[3] is costs  # the same search, reused
    assert all(np.array_equal(costs[k], v) for k, v in kept.items())
    cached.add(samples[-1][0] + 1 / fs, samples[-1][1] + 1.0)  # a new sample: a new search
    assert cached._cache is None
    assert not np.array_equal(cached.predict(0.05), first)
