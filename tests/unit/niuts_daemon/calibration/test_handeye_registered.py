"""Hand-eye with the tracker registered to the base: a Cartesian stage, which cannot rotate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.calibration import handeye
from niuts_daemon.calibration.phantom import CalibrationError
from niuts_daemon.cli import main


def _stage_poses(n: int, rng: np.random.Generator, x: np.ndarray, b_t: np.ndarray, noise: float):
    b_e = np.tile(np.eye(4), (n, 1, 1))
    b_e[:, :3, 3] = rng.uniform(-30, 30, (n, 3))  # translations only
    t_p = np.array([handeye.perturb(np.linalg.inv(b_t) @ m @ x, rng, noise, noise) for m in b_e])
    return b_e, t_p


def _truth():
    x = np.eye(4)
    x[:3, :3] = handeye.rotation([0.2, 1.0, -0.4], 0.05)
    x[:3, 3] = [2.0, -1.5, 1.0]
    b_t = np.eye(4)
    b_t[:3, :3] = handeye.rotation([1.0, 0.3, -0.2], 2.5)
    b_t[:3, 3] = [800.0, -400.0, -1200.0]
    return x, b_t


def test_a_registered_tracker_gives_the_marker_from_translations_alone():
    x, b_t = _truth()
    b_e, t_p = _stage_poses(20, np.random.default_rng(1), x, b_t, 0.05)
    r = handeye.solve_registered(b_e, t_p, b_t)
    rot, tr = handeye.pose_error(r.marker_to_ee, x)
    assert rot < 0.05 and tr < 0.05
    assert 0.01 < r.residual_mm.mean() < 0.2  # the tracker's noise, as it measures it


def test_without_noise_it_is_exact():
    x, b_t = _truth()
    b_e, t_p = _stage_poses(5, np.random.default_rng(2), x, b_t, 0.0)
    rot, tr = handeye.pose_error(handeye.solve_registered(b_e, t_p, b_t).marker_to_ee, x)
    assert rot < 1e-6 and tr < 1e-9


def test_unpaired_or_too_few_poses_are_refused():
    x, b_t = _truth()
    b_e, t_p = _stage_poses(5, np.random.default_rng(2), x, b_t, 0.0)
    with pytest.raises(CalibrationError, match="pair up"):
        handeye.solve_registered(b_e, t_p[:4], b_t)
    with pytest.raises(CalibrationError, match="at least"):
        handeye.solve_registered(b_e[:2], t_p[:2], b_t)


def test_the_command_line_uses_the_registration_when_the_poses_file_has_one(tmp_path):
    x, b_t = _truth()
    b_e, t_p = _stage_poses(12, np.random.default_rng(4), x, b_t, 0.02)
    poses = tmp_path / "poses.json"
    data = {"ee_to_base": b_e.tolist(), "marker_to_tracker": t_p.tolist(), "tracker_to_base": b_t.tolist()}
    poses.write_text(json.dumps(data))
    assert main(["calibrate", "hand-eye", "--poses", str(poses), "--json", str(tmp_path / "he.json")]) == 0
    rep = json.loads((tmp_path / "he.json").read_text())
    assert rep["method"] == "registered tracker"
    rot, tr = handeye.pose_error(np.array(rep["marker_to_ee"]), x)
    assert rot < 0.05 and tr < 0.05
