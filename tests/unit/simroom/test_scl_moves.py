"""The simulated SCL drive's moves: a move commanded while one runs starts at the speed the
motor has (a motor cannot stop at once), within VE/AC, and ends at rest on the target."""

from __future__ import annotations

import pytest

from simroom.devices.scl_drive import SimSclDrive, move_segments


def _run(distance, v0, vmax, amax):
    """Integrate the segments: the end position, end velocity, the largest speed reached."""
    p, v, top = 0.0, v0, abs(v0)
    for duration, acc in move_segments(distance, v0, vmax, amax):
        assert duration > 0 and abs(acc) <= amax + 1e-9
        p += v * duration + 0.5 * acc * duration * duration
        v += acc * duration
        top = max(top, abs(v))
    return p, v, top


@pytest.mark.parametrize(
    "distance, v0",
    [
        (1000.0, 0.0),  # from rest, long: cruises
        (50.0, 0.0),  # from rest, short: triangular
        (1000.0, 2000.0),  # moving toward it
        (20.0, 3000.0),  # toward it, too fast to stop in time: overshoots and comes back
        (-500.0, 2000.0),  # heading away: brakes, then returns
        (-500.0, -9000.0),  # faster than VE toward it: slows to VE first
        (0.0, 1500.0),  # asked to stay where it is while moving
    ],
)
def test_every_move_ends_at_rest_on_its_target_within_the_limits(distance, v0):
    vmax, amax = 5000.0, 100000.0
    p, v, top = _run(distance, v0, vmax, amax)
    assert p == pytest.approx(distance, abs=1e-6)
    assert v == pytest.approx(0.0, abs=1e-6)
    assert top <= max(vmax, abs(v0)) + 1e-6


def test_a_new_move_while_moving_keeps_the_motors_speed():
    d = SimSclDrive(position_steps=0)
    d.eg, d.ve, d.ac = 1000, 3.0, 30.0  # 3000 steps/s, 30000 steps/s^2
    d.enabled = True
    t0 = 100.0
    d._move(t0, 100000.0)
    pos1, v1, moving = d._state(t0 + 0.2)  # at full speed by now
    assert moving and v1 == pytest.approx(3000.0)
    d._move(t0 + 0.2, 200000.0)  # a farther target, mid-move
    pos2, v2, _ = d._state(t0 + 0.21)
    assert v2 == pytest.approx(3000.0)  # no stop: the former drive restarted from rest (v = 0)
    assert pos2 - pos1 == pytest.approx(30.0)
    d._move(t0 + 0.21, pos2 - 1000.0)  # back behind it: brakes at AC, never reverses at once
    _p3, v3, _ = d._state(t0 + 0.22)
    assert v3 == pytest.approx(3000.0 - 30000.0 * 0.01)


def test_no_speed_or_acceleration_plans_no_move_and_a_tiny_move_still_lands():
    assert move_segments(100.0, 0.0, 0.0, 1000.0) == [] and move_segments(100.0, 0.0, 10.0, 0.0) == []
    p, v, _top = _run(1e-9, 0.0, 1.0, 1.0)
    assert p == pytest.approx(1e-9, abs=1e-15) and v == pytest.approx(0.0, abs=1e-9)
