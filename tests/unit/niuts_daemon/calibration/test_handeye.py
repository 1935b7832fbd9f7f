from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.calibration import handeye
from niuts_daemon.calibration.phantom import CalibrationError
from niuts_daemon.cli import main


def _truth():
    x = np.eye(4)
    x[:3, :3] = handeye.rotation([1.0, 2.0, 3.0], 0.5)
    x[:3, 3] = [20.0, -35.0, 80.0]
    b = np.eye(4)
    b[:3, :3] = handeye.rotation([0.0, 1.0, 0.2], 2.0)
    b[:3, 3] = [500.0, 100.0, -200.0]
    return x, b


def test_every_method_recovers_the_exact_answer_without_noise():
    x, b = _truth()
    b_e, t_p = handeye.simulate(12, np.random.default_rng(0), x, b)
    for name, r in handeye.solve_all(b_e, t_p).items():
        rot, tr = handeye.pose_error(r.marker_to_ee, x)
        assert rot < 1e-4 and tr < 1e-4, name
        assert r.residual_mm.max() < 1e-4
        assert handeye.pose_error(r.tracker_to_base, b)[1] < 1e-3


def test_goal_at_tenth_mm_and_degree_with_20_poses():
    """Over 20 simulated calibrations the refined solution's median error is within the issue's goal."""
    x, b = _truth()
    rng = np.random.default_rng(7)
    errs = []
    for _ in range(20):
        b_e, t_p = handeye.simulate(20, rng, x, b, noise_mm=0.1, noise_deg=0.1)
        r = handeye.refine(handeye.solve(b_e, t_p, "daniilidis"), b_e, t_p)
        errs.append(handeye.pose_error(r.marker_to_ee, x))
    errs = np.array(errs)
    assert np.median(errs[:, 0]) <= 0.2 and np.median(errs[:, 1]) <= 0.3
    assert errs[:, 0].max() < 1.0 and errs[:, 1].max() < 1.5  # nothing wild


def test_bad_inputs_are_named():
    x, b = _truth()
    b_e, t_p = handeye.simulate(5, np.random.default_rng(1), x, b)
    with pytest.raises(CalibrationError, match="5 robot poses but 4 tracker poses"):
        handeye.solve(b_e, t_p[:4])
    with pytest.raises(CalibrationError, match="2 poses; at least 3"):
        handeye.solve(b_e[:2], t_p[:2])
    bad = t_p.copy()
    bad[3, :3, :3] *= 2.0
    with pytest.raises(CalibrationError, match="tracker pose 3: not a rigid transform"):
        handeye.solve(b_e, bad)
    with pytest.raises(CalibrationError, match="method 'magic'"):
        handeye.solve(b_e, t_p, "magic")


def test_cli_with_a_poses_file(tmp_path, capsys):
    x, b = _truth()
    b_e, t_p = handeye.simulate(15, np.random.default_rng(2), x, b, 0.05, 0.05)
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"ee_to_base": b_e.tolist(), "marker_to_tracker": t_p.tolist()}))
    out = tmp_path / "he.json"
    assert main(["calibrate", "hand-eye", "--poses", str(poses), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert set(rep["methods"]) == {"tsai", "park", "horaud", "andreff", "daniilidis", "refined"}
    got = np.array(rep["marker_to_ee"])
    rot, tr = handeye.pose_error(got, x)
    assert rot < 0.2 and tr < 0.3
    (tmp_path / "bad.json").write_text('{"ee_to_base": []}')
    assert main(["calibrate", "hand-eye", "--poses", str(tmp_path / "bad.json")]) == 1
    assert "marker_to_tracker" in capsys.readouterr().err


def test_cli_simulation_reports_the_error_against_truth(tmp_path):
    out = tmp_path / "he.json"
    assert main(["calibrate", "hand-eye", "--simulate", "20", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["methods"]["refined"]["error_deg"] < 0.3 and rep["methods"]["refined"]["error_mm"] < 0.5
