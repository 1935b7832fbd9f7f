from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from niuts_daemon.calibration import chain, handeye
from niuts_daemon.cli import main
from niuts_daemon.config import load_config
from tests.paths import DEFAULT_CONFIG

NOW = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)


def _probe_report(tmp_path, name, val_mm=1.2):
    m = np.eye(4)
    m[:3, :3] = handeye.rotation([0.2, 1.0, 0.1], 1.0) * [0.078, 0.074, 0.076]
    m[:3, 3] = [11.0, 46.0, -7.0]
    rep = {
        "image_to_probe": m.tolist(),
        "validation_3d_mm": {"mean": val_mm, "std": 0.5},
        "calibration_3d_mm": {"mean": 1.1, "std": 0.5},
        "image_size_px": [820, 616],
        "method": "N-wire",
        "date": "2026-05-30T10:00:00+00:00",
        "inputs": {"calibration": {"path": "cal.mha", "sha256": "a" * 64}},
    }
    p = tmp_path / f"probe-{name}.json"
    p.write_text(json.dumps(rep))
    return p, m


def _hand_eye_report(tmp_path, mm=0.15, deg=0.08):
    x = np.eye(4)
    x[:3, :3] = handeye.rotation([1.0, 2.0, 3.0], 0.5)
    x[:3, 3] = [20.0, -35.0, 80.0]
    rep = {
        "marker_to_ee": x.tolist(),
        "method": "daniilidis+refined",
        "date": "2026-05-30T11:00:00+00:00",
        "residuals": {"tracker_mm": mm, "tracker_deg": deg},
        "inputs": {"poses": {"path": "poses.json", "sha256": "b" * 64}},
    }
    p = tmp_path / "he.json"
    p.write_text(json.dumps(rep))
    return p, x


def _chain_file(tmp_path, created=NOW - dt.timedelta(days=2), **kw):
    pc, m = _probe_report(tmp_path, "center", kw.get("val_mm", 1.2))
    pl, _ = _probe_report(tmp_path, "lateral")
    he, x = _hand_eye_report(tmp_path, kw.get("mm", 0.15), kw.get("deg", 0.08))
    data = chain.build({"center": pc, "lateral": pl}, he, now=created)
    path = tmp_path / "chain.json"
    path.write_text(json.dumps(data))
    return path, m, x


def test_build_splits_the_scale_and_keeps_every_transform_with_its_provenance(tmp_path):
    path, m, x = _chain_file(tmp_path)
    c = chain.load(path)
    assert c.spacing_mm("center") == pytest.approx([0.078, 0.074])
    r = c.image_to_probe("center")
    assert r[:3, :3] @ r[:3, :3].T == pytest.approx(np.eye(3), abs=1e-12)
    # the rigid part times the spacing maps a pixel where PLUS's scaled matrix does
    px = np.array([400.0, 300.0])
    assert (r @ np.r_[px * c.spacing_mm("center"), 0, 1])[:3] == pytest.approx((m @ np.r_[px, 0, 1])[:3], abs=1e-9)
    assert c.probe_to_ee() == pytest.approx(x)
    e = c.data["planes"]["center"]["image_to_probe"]
    assert e["inputs"]["calibration"]["sha256"] == "a" * 64 and len(e["inputs"]["report"]["sha256"]) == 64
    assert c.residuals()["planes.center.image_to_probe.validation_3d_mm"] == 1.2
    assert c.residuals()["probe_to_ee.tracker_mm"] == 0.15


def test_validation_names_every_problem(tmp_path):
    path, *_ = _chain_file(tmp_path)
    data = json.loads(path.read_text())
    data["version"] = 7
    data["planes"]["center"]["spacing_mm"] = [0.1]
    data["probe_to_ee"]["matrix"][0][0] = 2.0
    del data["planes"]["lateral"]["image_to_probe"]["inputs"]
    with pytest.raises(chain.ChainError) as exc:
        chain.validate(data, "x.json")
    p = exc.value.problems
    assert "version: expected 1, got 7" in p
    assert "planes.center.spacing_mm: expected two pixel sizes in (0, 5] mm" in p
    assert "probe_to_ee.matrix: not a rigid transform" in p
    assert any(s.startswith("planes.lateral.image_to_probe.inputs: missing") for s in p)


def test_a_good_chain_arms(tmp_path):
    path, *_ = _chain_file(tmp_path)
    g = chain.ChainGuard(path, chain.ChainLimits(max_age_days=30), ["center", "lateral"])
    assert g.refusals(NOW) == []
    assert g.sha256 == chain.file_sha256(path)


def test_each_refusal_is_named(tmp_path):
    path, *_ = _chain_file(tmp_path)
    g = chain.ChainGuard(path, chain.ChainLimits(max_age_days=30), ["center", "lateral", "third"])
    assert g.refusals(NOW) == ["calibration file has no image_to_probe for plane(s) ['third']"]
    g = chain.ChainGuard(path, chain.ChainLimits(max_age_days=1), ["center"])
    (why,) = g.refusals(NOW)
    assert why.startswith("calibration is 2.0 days old") and "limit of 1 days" in why
    g = chain.ChainGuard(path, chain.ChainLimits(max_validation_3d_mm=1.0, max_hand_eye_residual_deg=0.05), ["center"])
    got = g.refusals(NOW)
    assert any("planes.center.image_to_probe validation 3-D error 1.200 mm is over the limit 1.0 mm" in r for r in got)
    assert any("probe_to_ee hand-eye residual 0.080 deg is over the limit 0.05 deg" in r for r in got)
    g = chain.ChainGuard(path, chain.ChainLimits(), ["center"])
    path.write_text(path.read_text().replace('"tracker_mm": 0.15', '"tracker_mm": 0.14'))
    (why,) = g.refusals(NOW)
    assert "changed since start-up" in why
    path.unlink()
    assert g.refusals(NOW) == [f"calibration file {path} is missing"]


def test_a_file_bad_at_startup_refuses_with_its_problem(tmp_path):
    bad = tmp_path / "chain.json"
    bad.write_text("{not json")
    (why,) = chain.ChainGuard(bad, chain.ChainLimits(), ["center"]).refusals(NOW)
    assert why.startswith("calibration file could not be used at start-up") and "not valid JSON" in why
    (why,) = chain.ChainGuard(tmp_path / "none.json", chain.ChainLimits(), []).refusals(NOW)
    assert "is missing" in why


def test_apply_to_config_replaces_the_typed_in_matrices(tmp_path):
    path, m, x = _chain_file(tmp_path)
    cfg = load_config(DEFAULT_CONFIG)
    c = chain.load(path)
    out = chain.apply_to_config(cfg, c)
    assert out.imaging.planes[0].spacing_mm == pytest.approx([0.078, 0.074])
    assert np.array(out.imaging.probe_to_ee) == pytest.approx(x)
    assert np.array(out.imaging.planes[1].image_to_probe) == pytest.approx(c.image_to_probe("lateral"))
    assert cfg.imaging.planes[0].spacing_mm == [0.3, 0.3]  # the original is untouched


def test_cli_chain_and_verify(tmp_path, capsys):
    pc, _ = _probe_report(tmp_path, "center")
    he, _ = _hand_eye_report(tmp_path)
    out = tmp_path / "chain.json"
    assert main(["calibrate", "chain", "--probe", f"center={pc}", "--hand-eye", str(he), "--out", str(out)]) == 0
    assert main(["calibrate", "verify", str(out)]) == 0
    assert main(["calibrate", "verify", str(out), "--config", str(DEFAULT_CONFIG)]) == 1
    assert "no image_to_probe for plane(s) ['lateral']" in capsys.readouterr().err
    assert (
        main(
            [
                "calibrate",
                "chain",
                "--probe",
                f"center={tmp_path / 'nope.json'}",
                "--hand-eye",
                str(he),
                "--out",
                str(out),
            ]
        )
        == 1
    )
    assert "nope.json" in capsys.readouterr().err
