"""Livewire segmentation on simulated lesions of known shape: Dice from 4 anchors, propagation, files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from niuts_daemon.planning.livewire import (
    LivewireError,
    LivewireParams,
    SliceContour,
    livewire,
    propagate,
    segment_slice,
)
from niuts_daemon.planning.phantom import Ellipsoid, breast_volume, dice
from niuts_daemon.planning.segmentation import (
    SegmentationError,
    _radii,
    anchors_to_slices,
    read_contours,
    segment,
    smooth_across_slices,
)
from niuts_daemon.volume.io import read_volume, write_volume
from tests.unit.niuts_daemon.planning.conftest import LESION, anchors_px


def _slices_with_section(vol, lesion, min_semi_mm):
    out = []
    for k in range(vol.data.shape[0]):
        sec = lesion.section(vol.origin[2] + k * vol.spacing[2])
        if sec is not None and min(sec) >= min_semi_mm:
            out.append(k)
    return out


def test_four_anchors_per_slice_give_dice_of_at_least_0_9(breast):
    vol, truth = breast
    ks = _slices_with_section(vol, LESION, 2.5)
    assert len(ks) >= 10
    scores = [
        dice(segment_slice(vol.data[k], k, anchors_px(vol, LESION, k)).mask(truth.shape[1:]), truth[k]) for k in ks
    ]
    assert min(scores) >= 0.9, scores


@pytest.mark.parametrize("seed", [11, 12])
def test_other_lesions_and_speckle(seed):
    les = Ellipsoid((-3.0, 2.0, 198.0), (7.0, 5.0, 4.0), yaw_deg=-40.0)
    vol, truth = breast_volume(les, seed=seed)
    ks = _slices_with_section(vol, les, 2.5)
    lab = np.zeros_like(truth)
    for k in ks:
        lab[k] = segment_slice(vol.data[k], k, anchors_px(vol, les, k, phase_deg=seed)).mask(truth.shape[1:])
    assert dice(lab[ks], truth[ks]) >= 0.9


def test_one_anchored_slice_propagates_through_the_lesion(breast):
    vol, truth = breast
    k0 = int(round((LESION.center[2] - vol.origin[2]) / vol.spacing[2]))
    seg = segment(vol, {k0: anchors_px(vol, LESION, k0)})
    labels = seg.labels().astype(bool)
    assert dice(labels, truth) >= 0.9
    # it stops where the lesion ends: nothing far above or below
    z_of = {k: vol.origin[2] + k * vol.spacing[2] for k in seg.contours}
    assert all(abs(z - LESION.center[2]) < LESION.semi_axes[2] + 1.0 for z in z_of.values())
    assert len(seg.contours) >= 15


def test_a_bright_lesion_propagates_too():
    les = Ellipsoid((0.0, 0.0, 200.0), (8.0, 6.0, 4.5), yaw_deg=15.0)
    vol, truth = breast_volume(les, tissue=90.0, lesion_grey=200.0, seed=7)
    k0 = int(round((les.center[2] - vol.origin[2]) / vol.spacing[2]))
    seg = segment(vol, {k0: anchors_px(vol, les, k0)})
    assert dice(seg.labels().astype(bool), truth) >= 0.9


def test_contours_are_in_base_coordinates_on_the_true_boundary(breast, tmp_path):
    vol, _ = breast
    k0 = int(round((LESION.center[2] - vol.origin[2]) / vol.spacing[2]))
    seg = segment(vol, {k0: anchors_px(vol, LESION, k0)}, propagate_slices=False)
    pts = seg.contour_mm(k0)
    d = pts - np.asarray(LESION.center)
    c, s = np.cos(np.radians(LESION.yaw_deg)), np.sin(np.radians(LESION.yaw_deg))
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    rho = np.sqrt((u / LESION.semi_axes[0]) ** 2 + (v / LESION.semi_axes[1]) ** 2)
    assert np.allclose(pts[:, 2], LESION.center[2], atol=0.26)
    assert abs(np.median(rho) - 1.0) < 0.1  # on the true ellipse, within a pixel or so
    out = tmp_path / "seg.json"
    out.write_text(json.dumps(seg.to_json("v.nrrd")))
    back = read_contours(out)
    assert np.allclose(back[k0], pts, atol=1e-3)


def test_bad_anchors_are_refused_with_the_reason(breast):
    vol, _ = breast
    with pytest.raises(SegmentationError, match="not one slice"):
        anchors_to_slices(vol, [[[0, 0, 199.0], [1, 0, 200.0], [0, 1, 201.0]]])
    with pytest.raises(SegmentationError, match="at least 3"):
        anchors_to_slices(vol, [[[0, 0, 200.0], [1, 0, 200.0]]])
    with pytest.raises(SegmentationError, match="outside the volume"):
        anchors_to_slices(vol, [[[0, 0, 500.0], [1, 0, 500.0], [0, 1, 500.0]]])
    with pytest.raises(ValueError, match="at least 3 anchors"):
        livewire(vol.data[20], [[1, 1], [5, 5]])


def test_cli_segment_writes_contours_and_labels(breast, tmp_path, niuts):
    vol, truth = breast
    write_volume(tmp_path / "scan.nrrd", vol)
    z = LESION.center[2]
    anchors = {"slices": [{"anchors_mm": LESION.boundary_points(z, 4, 10.0).tolist()}]}
    (tmp_path / "anchors.json").write_text(json.dumps(anchors))
    cmd = ["segment", "--volume", str(tmp_path / "scan.nrrd")]
    cmd += ["--anchors", str(tmp_path / "anchors.json"), "--out", str(tmp_path / "seg.json")]
    r = niuts(*cmd, "--labels", tmp_path / "labels.nrrd")
    assert r.returncode == 0, r.stderr
    lab = read_volume(tmp_path / "labels.nrrd")
    assert np.allclose(lab.origin, vol.origin) and dice(lab.data > 0, truth) >= 0.9
    assert json.loads((tmp_path / "seg.json").read_text())["format"] == "niuts-segmentation"
    # each slice on its own: other contours, and the regularised ones closer to the lesion
    r = niuts(*cmd, "--labels", tmp_path / "own.nrrd", "--smooth-slices", "0")
    assert r.returncode == 0, r.stderr
    own = read_volume(tmp_path / "own.nrrd")
    assert dice(own.data > 0, truth) < dice(lab.data > 0, truth)
    bad = niuts(*cmd, "--smooth-slices", "-1")
    assert bad.returncode == 2 and "--smooth-slices" in bad.stderr
    (tmp_path / "anchors.json").write_text("{}")
    bad = niuts(*cmd)
    assert bad.returncode == 2 and "slices" in bad.stderr


# -- the propagated contours regularised across slices ---------------------------------------


def _polygon(center, radii):
    th = np.linspace(0.0, 2 * np.pi, len(radii), endpoint=False)
    return np.asarray(center, float) + np.asarray(radii, float)[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)


def test_radii_of_a_star_shaped_contour_and_none_for_a_concave_one():
    circle = _polygon((40.0, 30.0), np.full(360, 12.0))
    r = _radii(circle, np.array([40.0, 30.0]), 90)
    assert r is not None and np.allclose(r, 12.0, atol=0.01)
    # a C: the rays through its opening cross it three times, far apart
    th = np.linspace(0.3, 2 * np.pi - 0.3, 200)
    outer = np.stack([40 + 12 * np.cos(th), 30 + 12 * np.sin(th)], axis=1)
    inner = np.stack([40 + 6 * np.cos(th[::-1]), 30 + 6 * np.sin(th[::-1])], axis=1)
    assert _radii(np.vstack([outer, inner]), np.array([40.0, 30.0]), 90) is None


def test_a_livewire_spur_and_a_pixel_zigzag_are_not_concavities():
    square = [(x, 10) for x in range(10, 30)] + [(30, y) for y in range(10, 30)]
    square += [(x, 30) for x in range(30, 10, -1)] + [(10, y) for y in range(30, 10, -1)]
    spur = square[:5] + [(14, 11), (14, 12), (14, 11), (14, 10)] + square[5:]  # out and back along the same pixels
    zigzag = square[:25] + [(29, 15), (30, 16)] + square[26:]  # a pixel's step back where a path joins
    c = np.array([20.0, 20.0])
    ref = _radii(np.array(square), c, 90)
    assert ref is not None
    assert np.allclose(_radii(np.array(spur), c, 90), ref)
    got = _radii(np.array(zigzag), c, 90)
    assert got is not None and np.abs(got - ref).max() <= 1.5


def test_smoothing_across_slices_brings_noisy_contours_to_the_surface_and_keeps_the_anchored_slice():
    rng = np.random.default_rng(3)
    true_r = 10.0 + 2.0 * np.sin(np.linspace(0, np.pi, 15))  # a smooth surface over 15 slices
    contours = {}
    for k, r in enumerate(true_r):
        noisy = _polygon((50.0, 40.0), r + rng.normal(0.0, 1.0, 120))  # a pixel of Livewire's wander
        contours[k] = SliceContour(k, noisy, noisy[:8], "anchors" if k == 7 else "propagated")
    out = smooth_across_slices(contours, LivewireParams())
    assert out[7] is contours[7]  # the operator's slice as drawn
    c = np.array([50.0, 40.0])

    def rms(cs):
        errs = [_radii(cs[k].points_px, c, 90) - true_r[k] for k in cs if k != 7]
        return float(np.sqrt(np.mean(np.square(errs))))

    assert rms(out) < 0.6 * rms(contours)


def test_a_concave_slice_is_left_as_it_is():
    th = np.linspace(0.3, 2 * np.pi - 0.3, 200)
    c_shape = np.vstack(
        [
            np.stack([40 + 12 * np.cos(th), 30 + 12 * np.sin(th)], axis=1),
            np.stack([40 + 6 * np.cos(th[::-1]), 30 + 6 * np.sin(th[::-1])], axis=1),
        ]
    )
    contours = {
        k: SliceContour(k, _polygon((40.0, 30.0), np.full(90, 11.0 + k)), np.zeros((4, 2)), "propagated")
        for k in range(5)
    }
    contours[2] = SliceContour(2, c_shape, np.zeros((4, 2)), "propagated")
    out = smooth_across_slices(contours, LivewireParams())
    assert out[2] is contours[2]
    # its neighbours are smoothed over their own runs (0-1 and 3-4), not through it
    assert all(out[k] is not contours[k] for k in (0, 1, 3, 4))


def test_regularising_the_propagation_raises_dice_on_the_phantom(breast):
    vol, truth = breast
    k0 = int(round((LESION.center[2] - vol.origin[2]) / vol.spacing[2]))
    anchored = {k0: anchors_px(vol, LESION, k0)}
    off = dice(segment(vol, anchored, LivewireParams(smooth_slices=0, smooth_rays=0)).labels().astype(bool), truth)
    on = dice(segment(vol, anchored).labels().astype(bool), truth)
    assert on > off and on >= 0.95, (off, on)


class _FailingScissors:
    """OpenCV's intelligent scissors, failing as it once did in the room after ``ok`` paths."""

    def __init__(self, real, ok: int):
        self.real, self.ok = real(), ok

    def __getattr__(self, name):
        return getattr(self.real, name)

    def getContour(self, *a, **kw):  # noqa: N802 (OpenCV's name)
        if self.ok <= 0:
            raise cv2.error("OpenCV(4.10.0) error: (-215:Assertion failed) Map is invalid. Contour loop is detected")
        self.ok -= 1
        return self.real.getContour(*a, **kw)


def test_a_livewire_failure_names_the_anchors_and_ends_the_propagation_there(breast, monkeypatch):
    vol, truth = breast
    k0 = int(round((LESION.center[2] - vol.origin[2]) / vol.spacing[2]))
    anchors = anchors_px(vol, LESION, k0)
    real = cv2.segmentation.IntelligentScissorsMB
    monkeypatch.setattr(cv2.segmentation, "IntelligentScissorsMB", lambda: _FailingScissors(real, 0))
    with pytest.raises(LivewireError, match=r"no path from anchor \(\d+, \d+\) to anchor .*Contour loop"):
        segment_slice(vol.data[k0], k0, anchors)
    # the seed slice and its next 2 slices up close (4 anchors, then 8 per propagated slice), the 3rd fails
    monkeypatch.setattr(cv2.segmentation, "IntelligentScissorsMB", real)
    seed = segment_slice(vol.data[k0], k0, anchors)
    left = iter([8, 8, 0])
    monkeypatch.setattr(cv2.segmentation, "IntelligentScissorsMB", lambda: _FailingScissors(real, next(left)))
    got = propagate(vol.data, seed, +1)
    assert [c.index for c in got] == [k0 + 1, k0 + 2]
