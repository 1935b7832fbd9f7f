"""The live frame against the planning scan (niuts_daemon.planning.registration): a tissue-fixed
speckle volume, frames sampled from it with the tissue moved, the displacement found or refused."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from niuts_daemon.planning.registration import match_planning, reslice
from niuts_daemon.volume.io import Volume

PIXEL_MM = 0.3
ROI = (30, 30, 64, 64)


@pytest.fixture(scope="module")
def tissue() -> Volume:
    """A 48 x 24 x 40 mm speckle field at 0.5 mm (x, y, z), correlated over about a millimetre."""
    rng = np.random.default_rng(5)
    raw = rng.normal(0.0, 1.0, (80, 48, 96)).astype(np.float32)  # (z, y, x): x and z of other sizes
    sm = np.stack([cv2.GaussianBlur(s, (0, 0), 1.0) for s in raw])
    sm = np.stack([cv2.GaussianBlur(sm[:, j, :], (0, 0), 1.0) for j in range(sm.shape[1])], axis=1)
    data = np.clip(100 + 60 * sm / sm.std(), 0, 255).astype(np.uint8)
    return Volume(data, np.array([0.0, 0.0, 280.0]), np.array([0.5, 0.5, 0.5]))


def _pix_to_base(y_mm: float) -> np.ndarray:
    """An x-z imaging plane at base y, 0.3 mm pixels: image x along base x, image y (depth) along +z."""
    m = np.eye(4)
    m[:3, 0] = (PIXEL_MM, 0.0, 0.0)
    m[:3, 1] = (0.0, 0.0, PIXEL_MM)
    m[:3, 2] = (0.0, -1.0, 0.0)
    m[:3, 3] = (5.0, y_mm, 282.0)
    return m


def _live(vol: Volume, pix_to_base: np.ndarray, moved_mm) -> np.ndarray:
    """The frame after the tissue moved by ``moved_mm``: pixel p sees the tissue that was at p - d."""
    shifted = pix_to_base.copy()
    shifted[:3, 3] -= np.asarray(moved_mm, dtype=float)
    img = reslice(vol, shifted, 0, 0, 110, 110)
    assert not np.isnan(img).any()
    return np.clip(img, 0, 255).astype(np.uint8)


def _match(vol, img, p2b, budget=2.0):
    return match_planning(vol, img, ROI, p2b, (PIXEL_MM, PIXEL_MM), search_mm=3.5, min_score=0.5, budget_mm=budget)


def test_reslice_samples_the_volume_on_the_frame_grid_and_marks_outside_nan(tissue):
    p2b = _pix_to_base(10.0)
    img = reslice(tissue, p2b, 0, 0, 10, 10)
    # pixel (0, 0) is at base (5, 10, 282) mm: voxel (10, 20, 4) exactly
    assert img[0, 0] == pytest.approx(float(tissue.data[4, 20, 10]), abs=1e-3)
    # pixel (5, 3) is at (6.5, 10, 282.9) mm: between voxels x 13 and z 5.8 (trilinear along z)
    want = 0.2 * float(tissue.data[5, 20, 13]) + 0.8 * float(tissue.data[6, 20, 13])
    assert img[3, 5] == pytest.approx(want, abs=1e-3)
    wide = reslice(tissue, p2b, 0, 0, 150, 10)  # x past 47.5 mm (the last voxel): outside; z is not
    assert np.isnan(wide[0, -1]) and not np.isnan(wide[0, 130])  # 44 mm: inside x, not inside z's 40
    far = reslice(tissue, p2b, 0, 0, 10, 200)  # 60 mm deep: past the volume's 40 mm (its x reaches 48)
    assert np.isnan(far[-1]).all() and not np.isnan(far[0]).any()


def test_a_tissue_at_rest_matches_the_scan_where_it_was(tissue):
    p2b = _pix_to_base(10.0)
    m = _match(tissue, _live(tissue, p2b, (0, 0, 0)), p2b)
    assert m.ok and m.score > 0.9 and m.moved_mm < 0.05, m


@pytest.mark.parametrize("moved", [(1.2, 0.0, 0.0), (0.0, 0.0, -0.9), (0.7, 0.0, 0.8)])
def test_an_in_plane_displacement_is_measured_in_base_mm(tissue, moved):
    p2b = _pix_to_base(10.0)
    m = _match(tissue, _live(tissue, p2b, moved), p2b)
    assert m.ok, m
    assert np.allclose(m.displacement_mm, moved, atol=0.1), (m.displacement_mm, moved)


def test_a_displacement_over_the_budget_fails_naming_it(tissue):
    p2b = _pix_to_base(10.0)
    m = _match(tissue, _live(tissue, p2b, (2.4, 0.0, 0.0)), p2b, budget=2.0)
    assert not m.ok and "moved 2.4" in m.why and "budget 2.00" in m.why


def test_out_of_the_plane_the_speckle_decorrelates_and_the_check_fails(tissue):
    p2b = _pix_to_base(10.0)
    m = _match(tissue, _live(tissue, p2b, (0.0, 3.0, 0.0)), p2b)
    assert not m.ok and "under 0.5" in m.why, m


def test_an_roi_outside_the_scanned_volume_fails(tissue):
    p2b = _pix_to_base(10.0)
    img = _live(tissue, p2b, (0, 0, 0))
    outside = _pix_to_base(30.0)  # the scan covered y 0-24 mm
    m = _match(tissue, img, outside)
    assert not m.ok and "leave the planning scan" in m.why


def test_an_roi_reaching_past_the_scans_depth_is_matched_on_the_part_inside(tissue):
    p2b = _pix_to_base(10.0)
    p2b[2, 3] = 291.0  # ROI rows 30-93 span z 300-319 mm, and their search 3.5 mm more: the scan ends at 319.5
    shifted = p2b.copy()
    shifted[:3, 3] -= (0.9, 0.0, 0.0)
    img = np.clip(np.nan_to_num(reslice(tissue, shifted, 0, 0, 110, 110)), 0, 255).astype(np.uint8)
    m = _match(tissue, img, p2b)
    assert m.ok and np.allclose(m.displacement_mm, (0.9, 0.0, 0.0), atol=0.1), m
    deeper = p2b.copy()
    deeper[2, 3] = 300.0  # under half of the ROI's rows have their search reach in the scan
    m = _match(tissue, img, deeper)
    assert not m.ok and "leave the planning scan" in m.why


def test_a_move_past_the_search_reach_fails_as_a_move(tissue):
    p2b = _pix_to_base(10.0)
    m = match_planning(
        tissue,
        _live(tissue, p2b, (3.2, 0, 0)),
        ROI,
        p2b,
        (PIXEL_MM, PIXEL_MM),
        search_mm=2.0,
        min_score=0.2,
        budget_mm=1.5,
    )
    assert not m.ok and "or more" in m.why and "moved" in m.why, m
