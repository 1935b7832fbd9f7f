"""Velocity feed-forward in the servo: a goal moving at constant speed is followed without the
lag v dt (1 - gain) / gain that the gain alone leaves, within the same speed and acceleration
limits, and with nothing fed forward the servo is exactly what it was."""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.robot import kinematics
from niuts_daemon.stages import ServoState, TargetEstimate, servo

KIN = kinematics.build(kinematics.xyz_robot())
VMAX = np.full(3, 45.2)
AMAX = np.full(3, 500.0)
FOCUS = KIN.forward(np.zeros(3))[:3, 3]  # the focus at joint zero (q -> focus is a translation here)


def _est(p):
    p = np.asarray(p, dtype=float)
    return TargetEstimate(True, p - FOCUS, p, FOCUS, 0.0, 0.9)


def _run(feed_forward: bool, gain: float, dt: float, v: np.ndarray, seconds: float = 2.5):
    """The servo on a target moving at v from the focus, the robot exactly where commanded;
    (last lag of the commanded focus behind the goal, velocities, accelerations)."""
    state, q = ServoState(), np.zeros(3)
    lags, vels = [], [np.zeros(3)]
    for k in range(int(seconds / dt)):
        t = k * dt
        goal = FOCUS + v * t
        state, cmd = servo(
            state, _est(goal), q, KIN, VMAX, gain, dt, True, t=t, amax=AMAX, goal_velocity=v if feed_forward else None
        )
        vels.append((cmd.setpoint - q) / dt)
        q = cmd.setpoint
        # the setpoint acts over the next cycle: compare it with where the goal is then
        lags.append(float(np.linalg.norm(KIN.forward(q)[:3, 3] - (goal + v * dt))))
    vels = np.asarray(vels)
    return lags, vels, np.diff(vels, axis=0)


@pytest.mark.parametrize("gain,dt", [(0.4, 1 / 15), (0.7, 1 / 30)])
def test_feed_forward_removes_the_lag_the_gain_leaves(gain, dt):
    v = np.array([20.0, 2.0, 8.0])  # a fast breath, mm/s
    lag_fb, _, _ = _run(False, gain, dt, v)
    lag_ff, vel, acc = _run(True, gain, dt, v)
    # the gain alone lags v dt / gain behind the goal one cycle on, more where the braking cap
    # (which sees only the distance left, not the goal's motion) holds it back
    assert lag_fb[-1] >= 0.95 * float(np.linalg.norm(v)) * dt / gain
    assert lag_ff[-1] < 0.02  # within 20 um once the start-up transient has decayed
    assert np.all(np.abs(vel) <= VMAX + 1e-9)
    assert np.all(np.abs(acc) <= AMAX * dt + 1e-9)


def test_without_feed_forward_the_servo_is_unchanged():
    state_a = state_b = ServoState()
    q = np.zeros(3)
    for k in range(40):
        goal = FOCUS + np.array([10.0 * np.sin(k / 5), 0.0, 3.0])
        state_a, a = servo(state_a, _est(goal), q, KIN, VMAX, 0.7, 1 / 30, True, t=k / 30, amax=AMAX)
        state_b, b = servo(
            state_b, _est(goal), q, KIN, VMAX, 0.7, 1 / 30, True, t=k / 30, amax=AMAX, goal_velocity=None
        )
        np.testing.assert_array_equal(a.setpoint, b.setpoint)
        q = a.setpoint


def test_feed_forward_never_exceeds_the_speed_limit_and_reports_the_lag():
    v = np.array([80.0, 0.0, 0.0])  # faster than the axes can go
    lags, vel, _ = _run(True, 0.7, 1 / 30, v, seconds=1.0)
    assert np.all(np.abs(vel) <= VMAX + 1e-9)
    assert lags[-1] > lags[10]  # it falls behind, as it must
