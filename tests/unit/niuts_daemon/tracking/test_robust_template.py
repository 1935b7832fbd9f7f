"""Fast masked NCC, the robust template build, its file format, and the offline CLI contract."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon.tracking import template as tm
from niuts_daemon.tracking import trajectory as tj
from niuts_daemon.tracking.ncc import PreparedTemplate, peak
from tests.paths import REPO


def speckle(rng, h, w, blur=1.5):
    img = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), blur)
    return ((img - img.min()) / np.ptp(img) * 230 + 10).astype(np.uint8)


def masked_ncc_direct(F, T, M, u, v):
    """Eq. 1-3 over the mask's pixels, written out."""
    h, w = T.shape
    sel = M > 0
    P = F[v : v + h, u : u + w].astype(float)[sel]
    Tt = T.astype(float)[sel]
    a, b = P - P.mean(), Tt - Tt.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return (a * b).sum() / den


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), keep=st.floats(0.4, 1.0))
def test_masked_scores_equal_eq_1_to_3_and_opencv(seed, keep):
    rng = np.random.default_rng(seed)
    img = speckle(rng, 70, 80)
    tpl = img[20:44, 30:58].copy()
    mask = (rng.random(tpl.shape) < keep).astype(np.uint8)
    mask[0, 0] = 1
    p = PreparedTemplate(tpl, mask, img.shape)
    sc = p.scores(img)
    for u, v in [(30, 20), (0, 0), (int(rng.integers(0, 52)), int(rng.integers(0, 46)))]:
        assert sc[v, u] == pytest.approx(masked_ncc_direct(img, tpl, mask, u, v), abs=2e-4)
    ref = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED, mask=mask)
    ref[~np.isfinite(ref)] = -1
    assert np.unravel_index(np.argmax(sc), sc.shape) == np.unravel_index(np.argmax(ref), ref.shape)


def test_unmasked_scores_equal_opencv():
    rng = np.random.default_rng(1)
    img = speckle(rng, 144, 144)
    tpl = img[40:104, 40:104].copy()
    sc = PreparedTemplate(tpl, None, img.shape).scores(img)
    np.testing.assert_allclose(sc, cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED), atol=2e-5)


def test_a_bank_sharing_the_regions_dfts_scores_as_each_entry_alone():
    """The phase bank's entries share the search region's DFTs (one template size, one region):
    every entry's map, masked or not, is the one it makes from the region on its own; a
    region's spectra prepared for another size are not taken."""
    rng = np.random.default_rng(3)
    img = speckle(rng, 144, 144)
    entries = []
    for k in range(5):
        tpl = img[30 + k : 94 + k, 40:104].copy()
        mask = None if k == 0 else (rng.random(tpl.shape) < 0.8).astype(np.uint8)
        entries.append(PreparedTemplate(tpl, mask, img.shape))
    shared = entries[0].spectra(img)
    for p in entries:
        np.testing.assert_array_equal(p.scores(img, shared), p.scores(img))
    other = PreparedTemplate(img[10:42, 10:42].copy(), None, (100, 100))
    np.testing.assert_array_equal(other.scores(img[:100, :100], shared), other.scores(img[:100, :100]))
    with pytest.raises(ValueError, match="region shape"):
        entries[0].spectra(img[:100, :100])


def test_constant_regions_are_minus_one_never_nan():
    rng = np.random.default_rng(2)
    img = speckle(rng, 100, 100)
    img[:, 50:] = 0  # shadow / lost contact
    tpl = img[10:40, 10:40].copy()
    mask = np.ones_like(tpl)
    mask[:5] = 0
    sc = PreparedTemplate(tpl, mask, img.shape).scores(img)
    assert np.all(np.isfinite(sc)) and sc.max() <= 1.0
    assert np.all(sc[:, 51:] == -1.0)
    x, y, s = peak(sc)
    assert (round(x), round(y)) == (10, 10) and s == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="constant"):
        PreparedTemplate(np.full((16, 16), 5, np.uint8), None, (40, 40))


def test_lowpass_keeps_breathing_and_removes_spikes():
    fs = 20.0
    t = np.arange(0, 30, 1 / fs)
    clean = np.column_stack([10 * np.sin(2 * np.pi * 0.25 * t), 3 * np.cos(2 * np.pi * 0.25 * t)])
    noisy = clean.copy()
    noisy[::37] += 6.0  # spike-like mismatches
    ml = tj.lowpass(noisy, 3.0, fs)
    assert np.abs(ml - clean)[40:-40].max() < 2.0 < np.abs(noisy - clean).max()
    f0, hi = tj.breathing_spectrum(clean, fs)
    assert f0 == pytest.approx(0.25, abs=0.04) and hi < 0.01
    b = tj.breathing(clean, fs, 30.0, 3.0)
    assert b.found and b.hz == pytest.approx(0.25, abs=0.04) and b.periods > 7
    ramp = np.column_stack([t * 0.8, t * 0.1])  # a stepper's travel: no period, whatever the spectrum says
    b = tj.breathing(ramp, fs, 30.0, 3.0)
    assert not b.found and "does not repeat" in b.why_not


def _sequence(n=300, fs=20.0, period=4.0):
    rng = np.random.default_rng(3)
    big = speckle(rng, 260, 300, blur=2.0)
    frames, ts = [], []
    for k in range(n):
        t = k / fs
        dx = 12 * np.sin(np.pi * t / period) ** 4
        m = np.float32([[1, 0, dx], [0, 1, 0.3 * dx]])
        img = cv2.warpAffine(big, m, (300, 260), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        img[:, 212:240] = (img[:, 212:240] * 0.1).astype(np.uint8)  # a fixed shadow the target moves into
        frames.append(img)
        ts.append(t)
    return frames, np.array(ts)


def test_robust_template_masks_the_shadow_and_saves_with_a_version(tmp_path):
    frames, ts = _sequence()
    t = tm.build(frames, ts, (170, 100, 40, 40))
    assert t.method == "robust" and t.image.shape == t.mask.shape == (40, 40)
    assert t.params["breathing_hz"] == pytest.approx(0.25, abs=0.06)
    # the template's right columns move into the shadow (x >= 212) near end-inhale: masked out
    assert t.params["shadow_pixels"] > 0
    assert t.mask[:, 37:].mean() < 0.3 and t.mask[:, :20].mean() > 0.7
    assert np.abs(t.ml_xy[:, 0] - 170).max() == pytest.approx(12, abs=1.5)
    p = tmp_path / "t.npz"
    tm.save(t, p)
    back = tm.load(p)
    np.testing.assert_array_equal(back.mask, t.mask)
    assert back.roi == (170, 100, 40, 40) and back.params["v_th"] == t.params["v_th"]
    assert t.bank_offsets is not None and len(t.bank_offsets) == len(t.bank)
    assert back.entry_offsets() == t.entry_offsets() and np.abs(t.bank_offsets).max() <= 0.5
    old = tmp_path / "old.npz"  # written before the entries' offsets were kept: none subtracted
    np.savez(old, **{k: v for k, v in np.load(p).items() if k != "bank_offsets"})
    assert tm.load(old).entry_offsets() == [(0.0, 0.0)] * len(t.bank)
    fields = dict(np.load(p).items())
    for bad_offsets in (np.full((len(t.bank), 2), np.nan), np.full((len(t.bank), 2), 3.0), np.zeros(len(t.bank))):
        bad = tmp_path / "bad_offsets.npz"  # every tracked position would be shifted by it
        np.savez(bad, **(fields | {"bank_offsets": bad_offsets}))
        with pytest.raises(tm.TemplateError, match="bank_offsets must be"):
            tm.load(bad)
    bad = tmp_path / "bad.npz"
    np.savez(bad, format_version=99)
    with pytest.raises(tm.TemplateError, match="format 99"):
        tm.load(bad)


def test_a_short_clip_still_builds_and_says_the_period_check_could_not_be_made():
    frames, ts = _sequence()  # the motion repeats every 4 s; 8 s are 2 periods
    t = tm.build(frames[:160], ts[:160], (170, 100, 40, 40))
    d = t.diagnostics
    assert t.method == "robust" and not d["period"]["found"]
    assert "2.0 breathing periods" in d["period"]["why_not"] and any(
        "breathing period" in c for c in d["checks_skipped"]
    )
    assert d["shadow_pixels"] > 0 and t.mask[:, 37:].mean() < 0.3  # steps 2-3 still ran along the measured path
    assert all(r["offset_px"] <= 0.5 for r in d["reference"] if r["kept"]) and d["bank_entries"] >= 1


def test_a_stepper_recording_without_breathing_builds_and_tracks():
    """A phantom on a stepper: a slow ramp, no period. Built, and the trajectory follows the ramp."""
    rng = np.random.default_rng(8)
    big = speckle(rng, 260, 300, blur=2.0)
    frames, ts = [], np.arange(120) / 10.0
    for t in ts:
        m = np.float32([[1, 0, 1.5 * t], [0, 1, 0.2 * t]])
        frames.append(cv2.warpAffine(big, m, (300, 260), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT))
    tpl = tm.build(frames, ts, (100, 100, 32, 32))
    assert not tpl.diagnostics["period"]["found"] and "does not repeat" in tpl.diagnostics["period"]["why_not"]
    np.testing.assert_allclose(tpl.ml_xy[:, 0] - 100, 1.5 * ts, atol=0.3)
    assert tpl.diagnostics["warnings"] == []


def test_a_plain_template_is_t_org_and_never_checked(tmp_path):
    frames, ts = _sequence()
    for roi, n in (((255, 100, 40, 40), 300), ((170, 100, 40, 40), 2)):  # leaves the image; two frames
        t = tm.build(frames[:n], ts[:n], roi, tm.BuildParams(method="plain"))
        x, y, w, h = roi
        np.testing.assert_array_equal(t.image, frames[0][y : y + h, x : x + w])
        assert t.method == "plain" and t.mask.all() and t.entries()[0][1] is None and len(t.entries()) == 1
    tm.save(t, tmp_path / "p.npz")
    assert tm.load(tmp_path / "p.npz").method == "plain"
    with pytest.raises(tm.TemplateError, match="not inside"):  # what cannot be built at all still is not
        tm.build(frames, ts, (290, 10, 40, 40), tm.BuildParams(method="plain"))


def test_bank_entries_that_do_not_register_to_t_org_are_named_and_dropped():
    frames, ts = _sequence()
    img = frames[0]
    off, s = tm.register_offset(img, 60, 60, img[62:102, 61:101].copy(), None)
    assert off == pytest.approx(np.hypot(1, 2), abs=0.1) and s > 0.99
    t = tm.build(frames, ts, (60, 60, 40, 40))
    ref = t.diagnostics["reference"]
    assert ref[0]["entry"] == 0 and ref[0]["offset_px"] < 0.05
    assert len(t.bank) == sum(r["kept"] for r in ref) >= 3
    assert all(r["offset_px"] <= 0.5 for r in ref if r["kept"])
    assert all(r["offset_px"] > 0.5 for r in ref if not r["kept"])


def test_template_build_and_track_cli_write_the_csv_contract(tmp_path):
    frames, ts = _sequence()
    folder = tmp_path / "pre"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), f)
    out = tmp_path / "t.npz"
    cmd = [sys.executable, "-m", "niuts_daemon.cli"]
    diag = tmp_path / "t.json"
    r = subprocess.run(
        cmd
        + ["template", "build", "--video", str(folder), "--roi", "60,60,40,40", "--out", str(out), "--fps", "20"]
        + ["--json", str(diag)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(diag.read_text())
    for key in ("period", "shadow_pixels", "texture_pixels", "v_th", "bank_entries", "reference", "warnings"):
        assert key in d, key
    assert d["period"]["found"] and d["period"]["hz"] == pytest.approx(0.25, abs=0.06) and d["roi"] == [60, 60, 40, 40]
    traj = tmp_path / "traj.csv"
    r = subprocess.run(
        cmd + ["track", "--video", str(folder), "--template", str(out), "--out", str(traj), "--fps", "20"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    rows = list(csv.reader(traj.open()))
    assert rows[0] == ["frame", "t_s", "x_px", "y_px", "score", "state"]
    assert len(rows) == 1 + len(frames)
    for row in rows[1:]:
        assert row[5] in ("tracking", "lost", "reacquiring")
        assert (row[2] == "") == (row[5] != "tracking") and (row[3] == "") == (row[5] != "tracking")
    # the first frame is searched whole and trusted after 3 consistent frames, like any re-acquisition
    assert [r[5] for r in rows[1:4]] == ["reacquiring", "reacquiring", "tracking"]
    assert float(rows[3][2]) == pytest.approx(60 + 12 * np.sin(np.pi * 0.1 / 4.0) ** 4, abs=0.1)
    xs = [float(r[2]) - 60 for r in rows[1:] if r[5] == "tracking"]
    assert max(xs) == pytest.approx(12, abs=1.0)  # follows the known motion
    r = subprocess.run(
        cmd + ["template", "build", "--video", str(folder), "--roi", "290,10,40,40", "--out", str(out), "--fps", "20"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 1 and "ROI (290, 10, 40, 40)" in r.stderr


def test_phase_bank_has_t_org_first_and_entries_at_other_phases(tmp_path):
    frames, ts = _sequence()
    t = tm.build(frames, ts, (60, 60, 40, 40))
    entries = t.entries()
    assert len(entries) >= 3 and t.params["bank_size"] == len(t.bank)
    np.testing.assert_array_equal(entries[0][0], t.image)
    np.testing.assert_array_equal(entries[0][1], t.mask)
    assert all(img.shape == (40, 40) and m.shape == (40, 40) for img, m in entries)
    p = tmp_path / "bank.npz"
    tm.save(t, p)
    np.testing.assert_array_equal(tm.load(p).bank, t.bank)
    plain = tm.build(frames, ts, (60, 60, 40, 40), tm.BuildParams(method="plain"))
    assert len(plain.entries()) == 1 and plain.entries()[0][1] is None


def test_tracker_refuses_an_ambiguous_ridge():
    """A laterally uniform texture (horizontal stripes) localises nothing along x: no position."""
    from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams

    rng = np.random.default_rng(4)
    rows = cv2.GaussianBlur(rng.normal(size=(200, 1)).astype(np.float32), (0, 0), 2)
    img = np.repeat(((rows - rows.min()) / np.ptp(rows) * 200 + 20).astype(np.uint8), 300, axis=1)
    img = np.clip(img.astype(int) + rng.integers(-3, 4, img.shape), 0, 255).astype(np.uint8)
    tr = PlaneTracker(img[80:112, 100:132].copy(), None, TrackerParams(predict=False))
    tr.start_at(100, 80, 0.0)
    out = tr.step(img, 0.05)
    assert out.state == "lost" and out.pos is None


def test_tracker_with_prediction_follows_known_motion_and_reacquires():
    from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams

    frames, ts = _sequence()
    t = tm.build(frames, ts, (60, 60, 40, 40))
    tr = PlaneTracker(t.image, t.mask, TrackerParams(), t.ml_xy, 20.0, entries=t.entries())
    tr.start_at(60, 60, ts[0])
    errs = []
    for k in range(1, 200):
        dx = 12 * np.sin(np.pi * ts[k] / 4.0) ** 4
        out = tr.step(frames[k], ts[k])
        assert out.state == "tracking", k
        errs.append(np.hypot(out.pos[0] - 60 - dx, out.pos[1] - 60 - 0.3 * dx))
    assert max(errs) < 0.3
    noise = np.random.default_rng(0).integers(0, 255, frames[0].shape, dtype=np.uint8)
    assert tr.step(noise, ts[200]).state == "lost"
    states = [tr.step(frames[k], ts[k]).state for k in range(201, 205)]
    assert states[:2] == ["reacquiring", "reacquiring"] and states[2] == "tracking"


def test_an_roi_over_a_sliding_boundary_is_built_on_the_part_holding_its_centre():
    """Two layers slide over each other (the upper moves 12 px, the lower 4 px per breath): an
    ROI across the boundary, its centre in the upper layer, is built on the upper layer, with a
    warning naming the shear; one inside a layer has no warning."""
    rng = np.random.default_rng(5)
    upper, lower = speckle(rng, 260, 300, blur=2.0), speckle(rng, 260, 300, blur=2.0)
    frames, ts = [], []
    for k in range(300):
        t = k / 20.0
        dx = 12 * np.sin(np.pi * t / 4.0) ** 4
        a = cv2.warpAffine(
            upper, np.float32([[1, 0, dx], [0, 1, 0]]), (300, 260), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
        )
        b = cv2.warpAffine(
            lower,
            np.float32([[1, 0, dx / 3], [0, 1, 0]]),
            (300, 260),
            flags=cv2.INTER_CUBIC,
            borderMode=cv2.BORDER_REFLECT,
        )
        frames.append(np.vstack([a[:130], b[130:]]))
        ts.append(t)
    ts = np.array(ts)
    t = tm.build(frames, ts, (120, 100, 40, 40))  # rows 100-139: 30 rows upper, 10 lower
    (warning,) = t.diagnostics["warnings"]
    assert "straddles tissues that move differently (shear)" in warning and "part holding the ROI's centre" in warning
    assert t.mask[32:].sum() == 0 and t.mask[:25].mean() > 0.7  # the lower layer's rows are masked out
    truth = 120 + 12 * np.sin(np.pi * ts / 4.0) ** 4
    assert np.abs(t.ml_xy[:, 0] - truth).max() < 1.0  # the upper layer's motion, not a blend
    ok = tm.build(frames, ts, (120, 40, 40, 40))
    assert ok.params["internal_motion_px"] < 1.0 and ok.diagnostics["warnings"] == []
    on = (120, 122, 40, 16)  # on the interface itself: barely half of it moves with its centre
    assert tm.build(frames, ts, on).diagnostics["shear_masked_pixels"] > 0.4 * 40 * 16
    with pytest.raises(tm.TemplateError, match=r"the part that moves with its centre is only 5\d % of it"):
        tm.build(frames, ts, on, tm.BuildParams(min_part=0.6))


def test_a_rigid_echo_swept_far_is_no_shear_however_its_shape_varies():
    """A wire echo swept 160 px back and forth (a freehand sweep: the speed varies), its width
    changing from frame to frame as the beam's angle does: its blocks' registration is noisy,
    and their slopes' noise times the long excursion read as 4 px of shear (a warning, on a
    rigid wire) before slopes had to differ beyond their standard errors. On the fCal sweeps
    the same noise masked the background off wire echoes (up to 29 px "apart")."""
    rng = np.random.default_rng(3)
    n, yy, xx = 150, *np.mgrid[0:300, 0:400]
    xs = 40 + 80 * (1 - np.cos(np.cumsum(rng.uniform(0.02, 0.12, n))))
    ys = 150 + 6 * np.sin(np.linspace(0, 3, n))
    frames = []
    for x, y in zip(xs, ys, strict=True):
        blob = 200 * np.exp(-(((xx - x) / (6.0 * rng.uniform(0.7, 1.4))) ** 2 + ((yy - y) / 2.5) ** 2))
        frames.append(np.clip(blob + rng.normal(6, 3, blob.shape) * (1 + blob / 40), 0, 255).astype(np.uint8))
    t = tm.build(frames, np.arange(n) / 12.8, (int(round(xs[0])) - 12, int(round(ys[0])) - 12, 24, 24))
    assert t.diagnostics["internal_motion_px"] < tm.BuildParams().max_internal_px
    assert t.diagnostics["shear_masked_pixels"] == 0
    assert not any("shear" in w for w in t.diagnostics["warnings"])


def test_slopes_that_differ_within_their_noise_are_no_separation():
    d, noisy = np.array([0.2, -0.03]), np.array([0.07, 0.04])
    assert tj._separation(d, noisy) == 0.0  # 2.96 standard errors apart
    assert tj._separation(d, noisy / 10) == pytest.approx(np.hypot(0.2, 0.03))
    assert tj._separation(d, np.array([np.nan, 0.04])) == pytest.approx(np.hypot(0.2, 0.03))  # no error: counts
    assert np.isnan(tj._separation(np.array([np.nan, 0.0]), noisy))


def test_a_pair_of_blocks_is_judged_on_the_difference_of_their_steps():
    """Both blocks' steps carry the whole's tracking noise (each is measured against it): it
    cancels in their difference, so a small real shear stands out of it, where each block's
    own errors, added, would hide it."""
    rng = np.random.default_rng(1)
    n = 200
    step = rng.normal(0.0, 1.0, n)
    common = rng.normal(0.0, 0.5, (n, 2))  # the whole's noise, in every block's step
    a = {i: (step[i], 0.05 * step[i] + common[i, 0] + rng.normal(0, 0.02), common[i, 1]) for i in range(n)}
    b = {i: (step[i], common[i, 0] + rng.normal(0, 0.02), common[i, 1]) for i in range(n)}
    assert tj._pair_separation(a, b, tj.SHEAR_SIGMAS) == pytest.approx(0.05, abs=0.01)
    fa = tj._slope(np.array([a[i] for i in range(n)]))
    fb = tj._slope(np.array([b[i] for i in range(n)]))
    assert fa is not None and fb is not None
    assert tj._separation(fa[0] - fb[0], np.hypot(fa[1], fb[1])) == 0.0  # the blocks' own errors hide it
    assert np.isnan(tj._pair_separation({i: a[i] for i in range(15)}, b, tj.SHEAR_SIGMAS))  # too few frames in common


def test_only_a_target_out_of_the_image_in_most_frames_is_refused():
    frames, ts = _sequence()  # the texture moves 12 px right at end-inhale; the frame is 300 px wide
    t = tm.build(frames, ts, (255, 100, 40, 40))  # out of the image in about 40 % of the frames: built
    assert 0.2 < t.diagnostics["edge_frames"] / len(frames) < 0.5
    with pytest.raises(
        tm.TemplateError, match="the original template is lost|leaves the image|inside the frame in only"
    ):
        tm.build(frames, ts, (259, 100, 40, 40))  # in about 70 %


def test_a_look_alike_of_one_bank_entry_is_not_trusted_the_target_is():
    """Independent evidence: a match that only one bank entry supports is not the target."""
    from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams

    rng = np.random.default_rng(9)
    target = speckle(rng, 32, 32)
    phases = [
        np.clip(target.astype(int) + rng.integers(-12, 13, target.shape), 0, 255).astype(np.uint8) for _ in range(3)
    ]
    stranger = speckle(rng, 32, 32)  # an entry cut where step 1 was on something else
    entries = [(e, np.ones_like(e)) for e in (*phases, stranger)]
    frame = speckle(rng, 200, 200)
    frame[80:112, 90:122] = target
    tr = PlaneTracker(target, None, TrackerParams(predict=False), entries=entries)
    tr.start_at(90, 80, 0.0)
    out = tr.step(frame, 0.05)
    assert out.state == "tracking" and out.pos == pytest.approx((90, 80), abs=0.2) and tr.last_support >= 3
    other = speckle(rng, 200, 200)
    other[82:114, 93:125] = stranger  # the target is gone; the stranger entry matches perfectly nearby
    out = tr.step(other, 0.1)
    assert out.state == "lost" and out.pos is None and out.why == "bank disagrees"


def _crossing_plane(start_phase_s: float, depth_mm: float = 5.5, n: int = 300, fs: float = 15.0, period: float = 4.0):
    """A plane the breathing crosses (the second probe's plane while the robot stays at home):
    the tissue moves along the plane's normal by up to ``depth_mm`` (the cos^4 breath of the
    room), so the slice under the ROI at the first frame is in the plane only part of each breath."""
    rng = np.random.default_rng(5)
    step = 0.25  # mm between the volume's slices; speckle correlates over about a mm in elevation
    vol = rng.normal(0, 1, (int(depth_mm / step) + 9, 120, 160)).astype(np.float32)
    vol = cv2.GaussianBlur(vol.reshape(vol.shape[0], -1), (1, 0), sigmaX=0.1, sigmaY=1.0).reshape(vol.shape)
    frames, ts = [], []
    for k in range(n):
        t = start_phase_s + k / fs
        z = depth_mm * np.sin(np.pi * t / period) ** 4 / step + 4
        i = int(z)
        s = (1 - (z - i)) * vol[i] + (z - i) * vol[i + 1]
        s = cv2.GaussianBlur(s, (0, 0), 1.5)
        frames.append(np.clip(128 + 40 * s / s.std(), 0, 255).astype(np.uint8))
        ts.append(k / fs)
    return frames, np.array(ts)


def test_a_target_in_the_plane_for_part_of_each_breath_is_built_with_a_warning():
    """Started at end-inhale, T_org is the inhale slice: out of the plane for most of each breath.
    Built on the frames it matches, saying so; a target that is hardly ever there is refused."""
    frames, ts = _crossing_plane(start_phase_s=2.0)
    t = tm.build(frames, ts, (60, 40, 40, 40))
    lost = [w for w in t.diagnostics["warnings"] if "the original template is lost in" in w]
    assert lost and "built on the" in lost[0], t.diagnostics["warnings"]
    assert t.diagnostics["outlier_frames"] > len(frames) / 2
    at_exhale = tm.build(*_crossing_plane(start_phase_s=0.0), (60, 40, 40, 40))  # in the plane most of the time
    assert not [w for w in at_exhale.diagnostics["warnings"] if "the original template is lost in" in w]
    with pytest.raises(tm.TemplateError, match=r"lost in \d+ of 300 pre-operative frames \(it must match in 90 %\)"):
        tm.build(frames, ts, (60, 40, 40, 40), tm.BuildParams(min_matched_fraction=0.9))


def test_the_clip_s_reference_frame_is_the_breathing_s_rest_in_every_plane():
    """A clip started at end-inhale: its first frame holds the tissue the ROI sees an instant
    each breath. The reference frame is found at the rest (end-exhale, from 2 s in), in the plane
    the breathing crosses as in one it does not, and a template cut there matches most of the
    clip; a still clip keeps its first frame."""
    crossing, ts = _crossing_plane(start_phase_s=2.0)
    rng = np.random.default_rng(3)
    base = rng.normal(0, 1, (200, 220)).astype(np.float32)
    base = cv2.GaussianBlur(base, (0, 0), 1.5)
    in_plane = []  # the other plane: the breathing moves the tissue along it (up to 12 px)
    for t in ts:
        dy = 12 * np.sin(np.pi * (t + 2.0) / 4.0) ** 4
        m = np.float32([[1, 0, 0], [0, 1, dy]])
        img = cv2.warpAffine(base, m, (220, 200), flags=cv2.INTER_LINEAR)[20:140, 20:180]
        in_plane.append(np.clip(128 + 40 * img / base.std() + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8))
    rois = [(60, 40, 40, 40), (60, 40, 40, 40)]
    r = tm.rest_frame([np.array(in_plane), np.array(crossing)], ts, rois)
    assert np.sin(np.pi * (r.t_s + 2.0) / 4.0) ** 4 < 0.1, r  # within a tenth of the breath's excursion of rest
    assert all(a > 2 * b for a, b in zip(r.recurrence, r.first_frame_recurrence, strict=True)), r
    k = r.frame
    t = tm.build(crossing[k:], ts[k:] - ts[k], rois[1])
    assert not [w for w in t.diagnostics["warnings"] if "the original template is lost in" in w]
    still = [in_plane[0]] * 60
    assert tm.rest_frame([np.array(still)], ts[:60], rois[:1]).frame == 0
    with pytest.raises(ValueError):
        tm.rest_frame([np.array(in_plane)], ts, rois)  # a plane without its ROI


def _shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """img moved by (dx, dy) px, sub-pixel (bicubic)."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_the_match_is_refined_to_the_continuous_maximum_not_the_parabola_s():
    """A target moved by fractions of a pixel: the parabola through three scores per axis is
    off by up to 0.07 px here (it assumes a symmetric peak); ECC from the peak is off by half
    as much on average (what remains is its own bilinear interpolation's bias, at most 0.05 px
    between the integers and the half-pixels). At the frame's edge there is no margin to
    refine in: the peak stands."""
    from niuts_daemon.tracking.ncc import refine

    rng = np.random.default_rng(11)
    base = speckle(rng, 160, 160, blur=2.0)
    tpl = base[60:92, 60:92].copy()
    parabola, refined = [], []
    for dx, dy in [(0.3, -0.2), (-0.45, 0.1), (0.25, 0.4), (0.0, 0.0), (0.5, -0.5)]:
        img = _shifted(base, dx, dy)
        region = img[50:110, 50:110]
        px, py, _ = peak(PreparedTemplate(tpl, None, region.shape).scores(region))
        x, y = 50 + px, 50 + py
        fine = refine(img, tpl, None, x, y)
        assert fine is not None
        parabola += [abs(x - 60 - dx), abs(y - 60 - dy)]
        refined += [abs(fine[0] - 60 - dx), abs(fine[1] - 60 - dy)]
    assert max(refined) < 0.05 and np.mean(refined) < 0.7 * np.mean(parabola), (refined, parabola)
    assert refine(base, tpl, None, 1.0, 60.0) is None  # 1 px from the left edge: no margin


def test_every_bank_entry_puts_the_target_at_the_reference_point_after_its_offset():
    """An entry cut 0.3 px off the target's reference point (step 1's trajectory off by that
    at its phase) carries 0.3 px into every frame it wins. Measured at the operator's frame and
    taken off its matches, it tracks the target where T_org does."""
    from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams

    rng = np.random.default_rng(12)
    base = speckle(rng, 200, 200, blur=2.0)
    roi = (80, 70, 32, 32)
    entry = _shifted(base, -0.3, 0.25)[70:102, 80:112].copy()  # the tissue 0.3 px right, 0.25 px up
    masks = np.ones((1, 32, 32), np.uint8)
    off = tm.entry_offsets(base, roi, entry[None], masks, 0.5)
    assert off[0] == pytest.approx((0.3, -0.25), abs=0.06)  # ECC's interpolation bias: up to 0.05 px
    frame = _shifted(base, 2.4, -1.7)  # the target moved: its top-left is now (82.4, 68.3)
    for offsets, expect_err in (([(0.0, 0.0)], 0.2), ([tuple(off[0])], 0.08)):
        tr = PlaneTracker(entry, None, TrackerParams(predict=False), offsets=offsets)
        tr.start_at(80.0, 70.0, 0.0)
        out = tr.step(frame, 0.1)
        assert out.state == "tracking"
        err = max(abs(out.pos[0] - 82.4), abs(out.pos[1] - 68.3))
        assert (err < expect_err) if expect_err < 0.1 else (err > expect_err), (offsets, out.pos)
