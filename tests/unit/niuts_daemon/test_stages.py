"""Pure stages: locating the target from two planes, the servo step, the power request."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon import stages
from niuts_daemon.config import load_config
from niuts_daemon.errors import Unreachable
from niuts_daemon.robot import kinematics
from niuts_daemon.robot.chain import image_to_ee
from niuts_daemon.tracking import plain
from tests.paths import DEFAULT_CONFIG

CFG = load_config(DEFAULT_CONFIG)
KIN = kinematics.build(CFG.robot)
GEOMS = tuple(stages.PlaneGeom(image_to_ee(CFG, i), tuple(p.spacing_mm)) for i, p in enumerate(CFG.imaging.planes))
FOCUS = np.asarray(CFG.robot.focus_in_ee_mm)
TPL = plain.Template(np.zeros((64, 64), np.uint8), (168, 168))


def _track(x, y, score=0.9):
    return plain.PlaneTrack("tracking", (x, y), score, (x, y))


def _focus_pixel_topleft():
    # template centre (top-left + 31.5) on the focus pixel (200, 200)
    return 200 - 31.5


@settings(max_examples=60, deadline=None)
@given(e=st.tuples(*(st.floats(-10, 10) for _ in range(3))), q=st.tuples(*(st.floats(-40, 40) for _ in range(3))))
def test_two_perpendicular_planes_recover_the_3d_error(e, q):
    e = np.asarray(e)
    f0 = _focus_pixel_topleft()
    # center plane: u along x, v along z; lateral plane: u along y, v along z (0.3 mm/px)
    tracks = (_track(f0 + e[0] / 0.3, f0 + e[2] / 0.3), _track(f0 + e[1] / 0.3, f0 + e[2] / 0.3))
    est = stages.locate(tracks, (TPL, TPL), GEOMS, KIN.forward(np.asarray(q)), FOCUS, 1.5)
    assert est.trusted
    np.testing.assert_allclose(est.error_mm, e, atol=1e-9)
    np.testing.assert_allclose(est.focus_mm, np.asarray(q) + FOCUS, atol=1e-9)
    assert est.disagreement_mm == pytest.approx(0.0, abs=1e-9)


def test_depth_disagreement_is_measured_and_limits_trust():
    f0 = _focus_pixel_topleft()
    tracks = (_track(f0, f0 + 1.0 / 0.3), _track(f0, f0 - 1.0 / 0.3))  # depths +1 and -1 mm
    est = stages.locate(tracks, (TPL, TPL), GEOMS, np.eye(4), FOCUS, 1.5)
    assert not est.trusted and est.error_mm is None
    assert est.disagreement_mm == pytest.approx(2.0)
    est = stages.locate(tracks, (TPL, TPL), GEOMS, np.eye(4), FOCUS, 2.5)
    assert est.trusted and est.error_mm[2] == pytest.approx(0.0, abs=1e-9)


def test_one_plane_leaves_the_out_of_plane_error_at_zero():
    f0 = _focus_pixel_topleft()
    est = stages.locate((_track(f0 + 3 / 0.3, f0 - 2 / 0.3),), (TPL,), GEOMS[:1], np.eye(4), FOCUS, 1.5)
    np.testing.assert_allclose(est.error_mm, [3.0, 0.0, -2.0], atol=1e-9)


def test_an_untrusted_plane_gives_no_position():
    lost = plain.PlaneTrack("lost", None, 0.2, (168.0, 168.0))
    est = stages.locate((_track(168.5, 168.5), lost), (TPL, TPL), GEOMS, np.eye(4), FOCUS, 1.5)
    assert not est.trusted and est.error_mm is None and est.error_norm is None
    assert stages.power_request(0.5, est, 1.5) == 0.0


def _est(err):
    err = np.asarray(err, dtype=float)
    focus = FOCUS.copy()
    return stages.TargetEstimate(True, err, focus + err, focus, 0.0, 0.9)


def test_servo_moves_toward_the_target_within_speed_limits():
    vmax = np.array([45.2, 45.2, 45.2])
    st0 = stages.ServoState()
    st1, cmd = stages.servo(st0, _est([10.0, 0.1, 0.0]), np.zeros(3), KIN, vmax, 0.7, 1 / 30, True)
    assert cmd.speed_limited
    np.testing.assert_allclose(cmd.setpoint, [45.2 / 30, 0.07, 0.0])
    st2, cmd2 = stages.servo(st1, _est([0.0, 0.0, 0.0]), np.zeros(3), KIN, vmax, 0.7, 1 / 30, True)
    # continues from its own setpoint, not from the measured position, while following
    assert cmd2.setpoint[0] < cmd.setpoint[0]


def test_servo_restarts_from_the_measured_position_after_losing_the_target():
    vmax = np.array([45.2] * 3)
    st1, _ = stages.servo(
        stages.ServoState(np.array([5.0, 5.0, 5.0])), _est([0, 0, 0]), np.zeros(3), KIN, vmax, 0.7, 1 / 30, True
    )
    lost = stages.TargetEstimate(False, None, None, FOCUS, np.nan, 0.1)
    st2, cmd = stages.servo(st1, lost, np.zeros(3), KIN, vmax, 0.7, 1 / 30, True)
    assert cmd.setpoint is None and st2.setpoint is None
    _, cmd3 = stages.servo(st2, _est([0.3, 0, 0]), np.array([1.0, 2.0, 3.0]), KIN, vmax, 1.0, 1 / 30, True)
    lim = 45.2 / 30  # started from the measured (1, 2, 3), toward the goal (0.3, 0, 0), speed-limited
    np.testing.assert_allclose(cmd3.setpoint, [0.3, 2.0 - lim, 3.0 - lim])


def test_servo_refuses_a_target_outside_the_joint_range():
    vmax = np.array([45.2] * 3)
    with pytest.raises(Unreachable, match="joint Z"):
        stages.servo(stages.ServoState(), _est([0, 0, 80.0]), np.zeros(3), KIN, vmax, 0.7, 1 / 30, True)


@pytest.mark.parametrize(
    "err, level",
    [
        ([0.5, 0, 0], 0.5),
        ([0.75, 0, 0], 0.5),
        ([1.125, 0, 0], 0.25),
        ([1.5, 0, 0], 0.0),
        ([1.6, 0, 0], 0.0),
        ([np.nan, 0, 0], 0.0),
    ],
)
def test_power_law_full_then_scaled_down_with_the_error_and_zero_at_the_limit(err, level):
    assert stages.power_request(0.5, _est(err), 1.5) == pytest.approx(level)


@pytest.mark.parametrize("planned", [1.2, -0.1, float("nan"), float("inf"), True, "0.5"])
def test_a_planned_level_outside_the_calibrated_range_is_rejected_not_clamped(planned):
    with pytest.raises(ValueError, match="calibrated range"):
        stages.power_request(planned, _est([0.1, 0, 0]), 1.5)


def test_a_lost_plane_leaves_a_partial_follow_point_but_no_error():
    f0 = _focus_pixel_topleft()
    lost = plain.PlaneTrack("lost", None, 0.2, (168.0, 168.0))
    est = stages.locate((_track(f0 + 3 / 0.3, f0 + 1 / 0.3), lost), (TPL, TPL), GEOMS, np.eye(4), FOCUS, 1.5)
    assert not est.trusted and est.error_mm is None and est.error_norm is None
    np.testing.assert_allclose(est.follow - FOCUS, [3.0, 0.0, 1.0], atol=1e-9)  # only what the centre plane sees
    assert stages.power_request(0.5, est, 1.5) == 0.0
    none = stages.locate((lost, lost), (TPL, TPL), GEOMS, np.eye(4), FOCUS, 1.5)
    assert none.follow is None


def test_the_power_law_takes_the_worst_error_of_the_settle_window():
    est = _est([0.1, 0, 0])
    assert stages.power_request(0.5, est, 1.5, recent=(0.2, 0.3)) == 0.5
    assert stages.power_request(0.5, est, 1.5, recent=(0.2, 1.6)) == 0.0  # one cycle over the limit: off
    assert stages.power_request(0.5, est, 1.5, recent=(None,)) == 0.0  # unknown: off
    assert stages.power_request(0.5, est, 1.5, recent=(1.125,)) == pytest.approx(0.25)  # the worst sets the level


def test_a_planes_own_view_of_the_error_is_its_in_plane_part_and_counts_for_power():
    """plane_error is the 3-D error projected onto the plane (never more than it); power is
    judged by the worst of it and the combined estimate, so planes that disagree on depth
    count against power."""
    f0 = _focus_pixel_topleft()
    centre, lateral = _track(f0 + 0.6 / 0.3, f0 + 0.4 / 0.3), _track(f0, f0 - 0.2 / 0.3)  # depths +0.4 / -0.2 mm
    assert stages.plane_error(centre, TPL, GEOMS[0], FOCUS) == pytest.approx(np.hypot(0.6, 0.4))
    assert stages.plane_error(lateral, TPL, GEOMS[1], FOCUS) == pytest.approx(0.2)
    # an aimed spot 0.6 mm along -x from the target: the centre plane (x, depth) sees the x error cancel
    assert stages.plane_error(centre, TPL, GEOMS[0], FOCUS, np.array([-0.6, 0.0, 0.0])) == pytest.approx(0.4)
    # ... and the lateral plane (y, depth) does not see x at all
    assert stages.plane_error(lateral, TPL, GEOMS[1], FOCUS, np.array([-0.6, 0.0, 0.0])) == pytest.approx(0.2)
    est = stages.locate((centre, lateral), (TPL, TPL), GEOMS, np.eye(4), FOCUS, 1.5)
    assert est.trusted and est.error_norm == pytest.approx(np.hypot(0.6, 0.1))  # depth averaged
    errs = tuple(stages.plane_error(t, TPL, g, FOCUS) for t, g in zip((centre, lateral), GEOMS, strict=True))
    est = dataclasses.replace(est, plane_errors_mm=errs)
    assert est.worst_error_mm == pytest.approx(np.hypot(0.6, 0.4)) and est.worst_error_mm > est.error_norm
    assert stages.power_request(0.5, est, 0.72) == 0.0  # the centre plane alone is past 0.72 mm
    assert stages.power_request(0.5, est, 1.5) == 0.5
    assert stages.plane_error(plain.PlaneTrack("lost", None, 0.2, (0.0, 0.0)), TPL, GEOMS[0], FOCUS) is None
    assert dataclasses.replace(est, plane_errors_mm=(None, 0.1)).worst_error_mm is None


@settings(max_examples=200, deadline=None)
@given(
    e=st.tuples(*(st.floats(-5, 5) for _ in range(3))),
    depth_skew=st.floats(-0.7, 0.7),
    limit=st.floats(0.3, 2.5),
    score=st.floats(0.0, 1.0),
)
def test_an_early_off_by_one_plane_is_never_undone_by_the_cycles_verdict(e, depth_skew, limit, score):
    """Whatever the planes see: when the early screen of one plane forbids power, the power
    law on the whole estimate gives zero (or the verdict fails on trust or correlation)."""
    from safety.interlocks import screen_plane

    e = np.asarray(e)
    f0 = _focus_pixel_topleft()
    tracks = (
        _track(f0 + e[0] / 0.3, f0 + (e[2] + depth_skew) / 0.3, score),
        _track(f0 + e[1] / 0.3, f0 + e[2] / 0.3, score),
    )
    est = stages.locate(tracks, (TPL, TPL), GEOMS, np.eye(4), FOCUS, 1.5)
    errs = tuple(stages.plane_error(t, TPL, g, FOCUS) for t, g in zip(tracks, GEOMS, strict=True))
    if est.error_mm is not None:
        est = dataclasses.replace(est, plane_errors_mm=errs)
    for tr, err in zip(tracks, errs, strict=True):
        why = screen_plane(tr.trusted, tr.score, 0.5, err, limit)
        if why == "servo_error_over_limit":
            assert stages.power_request(0.5, est, limit) == 0.0
        elif why == "correlation_low":
            assert est.min_score < 0.5
