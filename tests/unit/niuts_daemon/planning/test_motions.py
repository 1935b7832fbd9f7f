"""Robot motions outside tracking as checked joint paths: linear scan, rotation about the focus."""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.errors import Unreachable
from niuts_daemon.planning.motions import linear_scan, move_to_pose, rotate_about_focus
from niuts_daemon.robot import five_dof

KIN = five_dof.FiveDofParallel(five_dof.robot())


def _focus(q):
    return KIN.forward(q)[:3, 3]


def test_linear_scan_moves_the_focus_along_y_at_the_speed_with_the_beam_fixed():
    path = linear_scan(KIN, (20.0, -15.0, 300.0), 90.0, 0.0, "y", 30.0, 5.0, 1 / 15)
    assert path.t[-1] == pytest.approx(6.0)
    for t, q, f in zip(path.t, path.q, path.focus_mm, strict=True):
        assert np.allclose(_focus(q), f, atol=1e-6)
        assert np.allclose(KIN.forward(q)[:3, 2], [0, 0, 1], atol=1e-9)
        assert f[1] == pytest.approx(-15.0 + 5.0 * t)
    assert np.allclose(path.q[:, 1], path.focus_mm[:, 1])  # with phi = 0 the scan is J2 alone
    assert np.ptp(path.q[:, 2:], axis=0).max() < 1e-9


def test_rotation_about_the_focus_keeps_the_focus_still():
    path = rotate_about_focus(KIN, (20.0, 5.0, 300.0), 90.0, 0.0, 30.0, 20.0, 0.05)
    assert path.q[0, 0] == pytest.approx(0.0) and path.q[-1, 0] == pytest.approx(30.0)
    for q in path.q:
        assert np.allclose(_focus(q), (20.0, 5.0, 300.0), atol=1e-6)


def test_unreachable_samples_and_too_fast_joints_are_named():
    with pytest.raises(Unreachable, match=r"at t = .* joint J2 = .* outside its range"):
        linear_scan(KIN, (20.0, 80.0, 300.0), 90.0, 0.0, "y", 40.0, 5.0, 0.1)
    with pytest.raises(Unreachable, match=r"joint J2 would move at .* over its max_speed 45.2"):
        linear_scan(KIN, (20.0, -15.0, 300.0), 90.0, 0.0, "y", 30.0, 60.0, 0.1)
    with pytest.raises(Unreachable, match="slider rail"):
        move_to_pose(KIN, (90.0, 20.0, 0.0, 200.0, 0.0))
    with pytest.raises(ValueError, match="scan axis 'w'"):
        linear_scan(KIN, (20.0, 0.0, 300.0), 90.0, 0.0, "w", 10.0, 5.0, 0.1)
