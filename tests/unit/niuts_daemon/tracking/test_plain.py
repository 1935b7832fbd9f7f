"""The plain NCC tracker: eq. 1-3, sub-pixel peaks, the NaN traps, loss and re-acquisition."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon.tracking import plain
from niuts_daemon.tracking.plain import Template, TrackParams


def ncc_direct(F: np.ndarray, T: np.ndarray, u: int, v: int) -> float:
    """Eq. 1-3 of the NIUTS paper, written out: R(u, v) for the partial image at (u, v)."""
    M, N = T.shape
    P = F[v : v + M, u : u + N].astype(float)
    Tf = T.astype(float)
    a, b = P - P.mean(), Tf - Tf.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def speckle(rng, h, w, blur=1.5):
    img = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), blur)
    img = (img - img.min()) / np.ptp(img) * 255
    return img.astype(np.uint8)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), tx=st.integers(0, 40), ty=st.integers(0, 40))
def test_match_score_equals_eq_1_to_3(seed, tx, ty):
    rng = np.random.default_rng(seed)
    img = speckle(rng, 80, 90)
    tpl = Template.from_roi(img, (25, 20, 24, 20))
    noisy = np.clip(img.astype(int) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    x, y, s = plain.match(noisy, tpl, (tx, ty, tx + 30, ty + 30))
    bx, by = int(round(x)), int(round(y))
    assert s == pytest.approx(ncc_direct(noisy, tpl.image, bx, by), abs=1e-4)
    # and it is the maximum of eq. 1 over the window
    xs = range(max(0, tx), min(90 - 24, tx + 30) + 1)
    ys = range(max(0, ty), min(80 - 20, ty + 30) + 1)
    best = max(ncc_direct(noisy, tpl.image, u, v) for u in xs for v in ys)
    assert s == pytest.approx(best, abs=1e-4)


@pytest.mark.parametrize("shift", [(0.0, 0.0), (0.25, -0.4), (3.5, 1.2), (-7.3, 4.45)])
def test_sub_pixel_accuracy_on_known_shifts(shift):
    rng = np.random.default_rng(3)
    big = speckle(rng, 200, 220, blur=2.5)
    m = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(big, m, (220, 200), flags=cv2.INTER_CUBIC)
    tpl = Template.from_roi(big, (80, 70, 48, 48))
    x, y, s = plain.match(moved, tpl, (60, 50, 100, 90))
    assert s > 0.95
    assert x - 80 == pytest.approx(shift[0], abs=0.15)
    assert y - 70 == pytest.approx(shift[1], abs=0.15)


def test_masked_constant_patch_nan_is_never_a_match():
    rng = np.random.default_rng(5)
    img = speckle(rng, 120, 120)
    tpl_img = img[40:72, 40:72].copy()
    mask = np.ones_like(tpl_img, dtype=np.uint8)
    mask[:, :8] = 0
    tpl = Template(tpl_img, (40, 40), mask)
    frame = img.copy()
    frame[:, 80:] = 0  # an acoustic shadow: constant patches give NaN/inf under a mask
    raw = cv2.matchTemplate(frame, tpl_img, cv2.TM_CCOEFF_NORMED, mask=mask)
    assert not np.all(np.isfinite(raw)), "precondition: OpenCV produces non-finite scores here"
    x, y, s = plain.match(frame, tpl)
    assert np.isfinite(s) and s <= 1.0 + 1e-6
    assert (round(x), round(y)) == (40, 40)


def test_constant_template_is_refused_and_all_nan_gives_no_match():
    flat = np.full((50, 50), 7, np.uint8)
    with pytest.raises(ValueError, match="constant"):
        Template.from_roi(flat, (5, 5, 16, 16))
    tpl = Template(np.full((16, 16), 9, np.uint8), (0, 0), np.ones((16, 16), np.uint8))
    assert plain.match(flat, tpl) is None


def test_loss_then_reacquisition_after_consistent_frames():
    rng = np.random.default_rng(11)
    img = speckle(rng, 240, 320)
    tpl = Template.from_roi(img, (140, 100, 40, 40))
    p = TrackParams(search_radius_px=10, min_correlation=0.6, max_jump_px=8, reacquire_frames=3)
    tr = plain.start(tpl)
    tr = plain.step(tr, img, tpl, p)
    assert tr.trusted and tr.pos == pytest.approx((140, 100), abs=0.05)
    noise = rng.integers(0, 255, img.shape, dtype=np.uint8)  # contact lost: pure noise
    tr = plain.step(tr, noise, tpl, p)
    assert tr.state == "lost" and tr.pos is None and not tr.trusted
    moved = np.roll(img, (30, -50), axis=(0, 1))  # the target comes back far away
    states = []
    for _ in range(3):
        tr = plain.step(tr, moved, tpl, p)
        states.append(tr.state)
    assert states == ["reacquiring", "reacquiring", "tracking"]
    assert tr.pos == pytest.approx((90, 130), abs=0.05)


def test_jump_beyond_the_limit_is_a_loss():
    rng = np.random.default_rng(2)
    img = speckle(rng, 200, 200)
    tpl = Template.from_roi(img, (80, 80, 32, 32))
    p = TrackParams(search_radius_px=30, min_correlation=0.5, max_jump_px=5, reacquire_frames=2)
    tr = plain.step(plain.start(tpl), np.roll(img, 12, axis=1), tpl, p)
    assert tr.state == "lost" and tr.pos is None


def test_coarse_to_fine_finds_the_same_peak_as_the_full_search():
    rng = np.random.default_rng(9)
    img = speckle(rng, 300, 400, blur=2.0)
    tpl = Template.from_roi(img, (210, 130, 64, 64))
    shifted = cv2.warpAffine(img, np.float32([[1, 0, -57.3], [0, 1, 31.6]]), (400, 300))
    full = plain.match(shifted, tpl)
    fast = plain.search_frame(shifted, tpl)
    assert fast[0] == pytest.approx(full[0], abs=1e-3) and fast[1] == pytest.approx(full[1], abs=1e-3)
