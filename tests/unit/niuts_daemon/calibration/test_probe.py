from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.calibration import probe, synthetic
from niuts_daemon.calibration.phantom import CalibrationError
from niuts_daemon.cli import main

from .conftest import DEVICESET, known_image_to_probe, needs_plus


def _observations(phantom, m, n, rng, noise_px=0.0):
    poses = synthetic.sweep_poses(phantom, m, n, rng)
    dots = synthetic.wire_crossings(phantom, m, poses) + rng.normal(0, noise_px, (n, 3, 3, 2))
    mid = np.zeros((n, 3, 3))
    for f in range(n):
        ph2p = np.linalg.inv(poses[f])
        for k, nw in enumerate(phantom.nwires):
            d = dots[f, k]
            alpha = np.linalg.norm(d[1] - d[0]) / np.linalg.norm(d[2] - d[0])
            mid[f, k] = (ph2p @ np.append(nw.middle_point(alpha), 1))[:3]
    return probe.Observations(np.arange(n), dots, poses, mid, n)


@needs_plus
def test_exact_crossings_give_the_exact_matrix(phantom):
    m = known_image_to_probe()
    obs = _observations(phantom, m, 30, np.random.default_rng(0))
    got, kept = probe.solve_image_to_probe(obs)
    assert got == pytest.approx(m, abs=1e-8)
    assert probe.errors_3d(obs, got).max() < 1e-8
    assert np.abs(probe.errors_2d(obs, got, phantom)).max() < 1e-6
    assert probe.wire_distances(obs, got, phantom).max() < 1e-6


@needs_plus
def test_noise_and_outliers(phantom):
    rng = np.random.default_rng(1)
    m = known_image_to_probe()
    obs = _observations(phantom, m, 60, rng, noise_px=0.5)
    obs.middle_probe[5, 1] += [8.0, -6.0, 5.0]  # a mislabelled N in one frame
    got, kept = probe.solve_image_to_probe(obs)
    assert not kept[5, 1]
    assert kept.sum() >= kept.size - 10
    assert np.linalg.norm(got[:3, 3] - m[:3, 3]) < 0.3
    assert np.linalg.norm(got[:3, :2] - m[:3, :2], axis=0) == pytest.approx([0, 0], abs=5e-4)
    e = probe.stats(probe.errors_3d(obs, got))
    assert 0.01 < e.mean < 0.5 and e.mean <= e.mean_all


def test_stats_trims_the_worst_five_percent():
    s = probe.stats(np.r_[np.ones(95), np.full(5, 100.0)])
    assert (s.mean, s.std, s.max, s.n) == (1.0, 0.0, 100.0, 100)
    assert s.mean_all == pytest.approx(5.95)


@needs_plus
def test_too_few_frames_is_refused(phantom):
    obs = _observations(phantom, known_image_to_probe(), 5, np.random.default_rng(2))
    with pytest.raises(CalibrationError, match="5 segmented frames; at least 10"):
        probe.solve_image_to_probe(obs)


@needs_plus
def test_synthetic_sequence_end_to_end(phantom):
    rng = np.random.default_rng(5)
    m = known_image_to_probe()
    seq = synthetic.tracked_sequence(phantom, m, synthetic.sweep_poses(phantom, m, 16, rng), rng)
    seg = probe.segment_sequence(seq, phantom, (True, False))
    assert len(seg[True]) == 16 and len(seg[False]) == 0
    f = probe.fit(seq, phantom, seg[True], True, True)
    assert np.linalg.norm(f.image_to_probe[:3, 3] - m[:3, 3]) < 0.2
    wrong = probe.fit(seq, phantom, seg[True], True, False)
    assert (
        probe.errors_3d(wrong.obs, wrong.image_to_probe).mean() > 10 * probe.errors_3d(f.obs, f.image_to_probe).mean()
    )


def _angle_deg(a, b):
    def rot(x):
        u, _, vt = np.linalg.svd(x[:3, :3] / np.linalg.norm(x[:3, :3], axis=0))
        return u @ vt

    r = rot(a) @ rot(b).T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def test_cli_names_a_missing_file(tmp_path, capsys):
    rc = main(
        [
            "calibrate",
            "probe",
            "--calibration",
            str(tmp_path / "no.mha"),
            "--validation",
            str(tmp_path / "no.mha"),
            "--phantom",
            str(DEVICESET),
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err
    assert "no.mha" in err or "cannot read" in err


@needs_plus
def test_simulated_scan_files_calibrate_to_the_known_answer(tmp_path):
    """The whole command line on PLUS files written by `niuts calibrate simulate` (tracker, reference, phantom)."""
    scan = tmp_path / "scan"
    assert (
        main(
            [
                "calibrate",
                "simulate",
                "--phantom",
                str(DEVICESET),
                "--out",
                str(scan),
                "--frames",
                "24",
                "--validation-frames",
                "12",
            ]
        )
        == 0
    )
    out = tmp_path / "probe.json"
    args = ["--calibration", str(scan / "calibration.igs.mha"), "--validation", str(scan / "validation.igs.mha")]
    assert main(["calibrate", "probe", *args, "--phantom", str(DEVICESET), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    truth = np.array(json.loads((scan / "truth.json").read_text())["image_to_probe"])
    m = np.array(rep["image_to_probe"])
    assert rep["frames_used"] == 24 and rep["validation_frames_used"] == 12
    assert np.linalg.norm(m[:3, 3] - truth[:3, 3]) < 0.3
    assert _angle_deg(m, truth) < 0.3
    assert rep["pixel_size_mm"] == pytest.approx([0.078, 0.074], rel=0.01)
    assert rep["validation_3d_mm"]["mean"] < 0.1


@needs_plus
def test_a_sequence_without_poses_is_refused_by_name(tmp_path, capsys):
    from drivers.imaging.plus import write_sequence

    bare = tmp_path / "bare.igs.mha"
    write_sequence(bare, np.zeros((3, 64, 64), np.uint8), [0.0, 0.1, 0.2])
    rc = main(
        ["calibrate", "probe", "--calibration", str(bare), "--validation", str(bare), "--phantom", str(DEVICESET)]
    )
    assert rc == 1
    assert "no frame has both ProbeToTrackerTransform and ReferenceToTrackerTransform" in capsys.readouterr().err
