from __future__ import annotations

import numpy as np
import pytest

from drivers.imaging.plus import read_sequence
from niuts_daemon.calibration import synthetic
from niuts_daemon.calibration.plus_results import read_plus_results
from niuts_daemon.calibration.segmentation import candidate_dots, segment_frame

from .conftest import CAL, RESULTS, known_image_to_probe, needs_plus


@needs_plus
def test_synthetic_frames_give_the_true_crossings_and_reject_the_wall(phantom):
    rng = np.random.default_rng(3)
    m = known_image_to_probe()
    poses = synthetic.sweep_poses(phantom, m, 8, rng)
    truth = synthetic.wire_crossings(phantom, m, poses)
    for pose_truth in truth:
        img = synthetic.render(pose_truth, rng)
        dots = candidate_dots(img, phantom.segmentation)
        # the floor (a long bright line at y = 526) is gone, the nine echoes are the strongest candidates
        assert all(abs(d.y - 526) > 10 for d in dots[:9])
        got = segment_frame(img, phantom)[True]
        assert got is not None
        # lines in the definition's order, dots along +x; the sweep puts wire 1 on the right
        assert got[:, ::-1] == pytest.approx(pose_truth, abs=0.5)
        assert segment_frame(img, phantom, (False,))[False] is None  # 25 mm N on top: only one order fits


@needs_plus
def test_no_pattern_in_speckle(phantom):
    rng = np.random.default_rng(4)
    img = synthetic.render(np.zeros((0, 2)), rng)
    assert segment_frame(img, phantom)[True] is None


@needs_plus
def test_real_fcal_frames_match_plus_segmentation(phantom):
    seq = read_sequence(CAL)
    ref = read_plus_results(RESULTS)
    dist = []
    for i in range(0, len(seq), 23):
        got = segment_frame(seq.frames[i], phantom)[True]
        assert got is not None, f"frame {i} not segmented"
        dist.extend(np.linalg.norm(got[:, ::-1].reshape(-1, 2) - ref.calibration_points[i], axis=1))
    assert np.median(dist) < 0.05
    assert max(dist) < 0.5


def test_rejects_non_grey_images(phantom):
    with pytest.raises(ValueError, match="2-D uint8"):
        candidate_dots(np.zeros((10, 10, 3), np.uint8), phantom.segmentation)


@needs_plus
def test_clutter_and_a_missing_echo(phantom):
    rng = np.random.default_rng(11)
    m = known_image_to_probe()
    poses = synthetic.sweep_poses(phantom, m, 6, rng)
    truth = synthetic.wire_crossings(phantom, m, poses)
    for t in truth:
        # five stray echoes at 60 % of the wires' amplitude, away from them: the pattern is still the wires
        # (as PLUS's, the choice among consistent sets is by intensity: strays as bright as the wires that
        # happen to line up with two of them can win; the calibration's outlier rejection is the next guard)
        stray = rng.uniform([60, 60], [760, 556], (40, 2))
        stray = stray[np.min(np.linalg.norm(stray[:, None] - t.reshape(1, -1, 2), axis=2), axis=1) > 25][:5]
        amps = np.r_[np.full(9, 220.0), np.full(len(stray), 130.0)]
        got = segment_frame(synthetic.render(np.concatenate([t.reshape(-1, 2), stray]), rng, amplitudes=amps), phantom)[
            True
        ]
        assert got is not None and got[:, ::-1] == pytest.approx(t, abs=0.5)
        # one wire's echo gone (shadowed): no pattern rather than a wrong one
        assert segment_frame(synthetic.render(t.reshape(-1, 2)[1:], rng), phantom)[True] is None
