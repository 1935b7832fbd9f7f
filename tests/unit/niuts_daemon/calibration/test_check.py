from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.calibration import chain, check, handeye
from niuts_daemon.calibration.phantom import CalibrationError
from niuts_daemon.cli import main
from niuts_daemon.robot import kinematics

from .test_chain import _chain_file


def _observations(c, rng, n=40, ee_offset=(0.0, 0.0, 0.0)):
    """Points where the true chain (c, end-effector displaced by ee_offset in its own frame) sees them."""
    pts = []
    for _ in range(n):
        ee = np.eye(4)
        ee[:3, :3] = handeye.rotation(rng.normal(0, 1, 3), np.radians(rng.uniform(0, 20)))
        ee[:3, 3] = rng.uniform(-50, 50, 3)
        uv = rng.uniform([50, 50], [750, 550])
        true_ee = ee.copy()
        true_ee[:3, 3] += ee[:3, :3] @ np.asarray(ee_offset)
        truth = check.image_to_base(c, "center", true_ee, uv)
        pts.append({"plane": "center", "pixel": uv.tolist(), "truth_mm": truth.tolist(), "ee_to_base": ee.tolist()})
    return pts


def test_the_true_chain_has_no_error_and_an_offset_shows_as_its_size(tmp_path):
    path, *_ = _chain_file(tmp_path)
    c = chain.load(path)
    rng = np.random.default_rng(0)
    s = check.check_points(c, _observations(c, rng)).summary()
    assert s["points"] == 40 and s["max_dd_mm"] < 1e-9
    s = check.check_points(c, _observations(c, rng, ee_offset=np.array([1.0, 0.0, 0.0]))).summary()
    # the chain misses the end-effector's 1 mm: every point is 1 mm off, whatever the pose
    assert s["mean_mm"]["dd"] == pytest.approx(1.0) and s["std_mm"]["dd"] == pytest.approx(0.0, abs=1e-9)


def test_joints_through_the_kinematics_and_the_cli(tmp_path, capsys):
    from niuts_daemon.config import load_config
    from tests.paths import DEFAULT_CONFIG

    path, *_ = _chain_file(tmp_path)
    c = chain.load(path)
    kin = kinematics.build(load_config(DEFAULT_CONFIG).robot)  # the XYZ stage
    q = np.array([5.0, -3.0, 2.0])
    truth = check.image_to_base(c, "center", kin.forward(q), [400, 300])
    pts = tmp_path / "points.json"
    pts.write_text(
        json.dumps(
            {"points": [{"plane": "center", "pixel": [400, 300], "truth_mm": truth.tolist(), "joints": q.tolist()}]}
        )
    )
    out = tmp_path / "check.json"
    assert (
        main(
            [
                "calibrate",
                "check",
                "--chain",
                str(path),
                "--points",
                str(pts),
                "--config",
                str(DEFAULT_CONFIG),
                "--json",
                str(out),
            ]
        )
        == 0
    )
    assert json.loads(out.read_text())["max_dd_mm"] < 1e-9
    assert main(["calibrate", "check", "--chain", str(path), "--points", str(pts)]) == 1
    assert "pass --config" in capsys.readouterr().err


def test_unknown_plane_is_named(tmp_path):
    path, *_ = _chain_file(tmp_path)
    with pytest.raises(CalibrationError, match="no plane 'third'"):
        check.check_points(
            chain.load(path), [{"plane": "third", "pixel": [0, 0], "truth_mm": [0, 0, 0], "ee_to_base": np.eye(4)}]
        )
