"""Step 1 of the robust template: the ROI's trajectory through the pre-operative recording.

* :func:`track_org` tracks T_org (optionally under a mask) frame to frame, drift-corrected
  against T_org itself (Matthews, Ishikawa & Baker, *The template update problem*, 2004).
* :func:`clean_trajectory` interpolates the frames where it could not be matched.
* :func:`lowpass` is the 3 Hz zero-phase low-pass into the maximum-likelihood trajectory.
* :func:`breathing` says whether the recording holds a breathing period at all (a phantom on a
  stepper, a breath hold or a short clip does not) and how many periods.
* :func:`block_motion` measures how the ROI's parts move relative to each other: an ROI
  across a shear zone (the abdominal wall sliding over the liver) has no single motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from niuts_daemon.tracking.ncc import PreparedTemplate, peak, search_box


def _biquad_lowpass(fc: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of a 2nd-order Butterworth low-pass (bilinear transform)."""
    k = math.tan(math.pi * fc / fs)
    q = 1 / math.sqrt(2)
    norm = 1 / (1 + k / q + k * k)
    b = np.array([k * k * norm, 2 * k * k * norm, k * k * norm])
    a = np.array([1.0, 2 * (k * k - 1) * norm, (1 - k / q + k * k) * norm])
    return b, a


def _lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray) -> np.ndarray:
    y = np.zeros_like(x)
    for i in range(len(x)):
        y[i] = b[0] * x[i] + (b[1] * x[i - 1] if i > 0 else b[1] * x[0]) + (b[2] * x[i - 2] if i > 1 else b[2] * x[0])
        y[i] -= (a[1] * y[i - 1] if i > 0 else a[1] * x[0]) + (a[2] * y[i - 2] if i > 1 else a[2] * x[0])
    return y


def lowpass(x: np.ndarray, fc: float, fs: float) -> np.ndarray:
    """Zero-phase (forward-backward) Butterworth low-pass of each column, reflect-padded."""
    if fc >= 0.5 * fs or len(x) < 4:
        return np.asarray(x, dtype=float).copy()
    b, a = _biquad_lowpass(fc, fs)
    n = min(len(x) - 1, int(3 * fs / fc))
    out = np.empty_like(x, dtype=float)
    for j in range(x.shape[1]):
        c = x[:, j].astype(float)
        padded = np.concatenate([2 * c[0] - c[n:0:-1], c, 2 * c[-1] - c[-2 : -n - 2 : -1]])
        y = _lfilter(b, a, padded)
        y = _lfilter(b, a, y[::-1])[::-1]
        out[:, j] = y[n : n + len(c)]
    return out


def principal(xy: np.ndarray) -> np.ndarray:
    """The trajectory projected on its principal direction (zero mean)."""
    z = xy - xy.mean(axis=0)
    _, _, vt = np.linalg.svd(z, full_matrices=False)
    return z @ vt[0]


def breathing_spectrum(xy: np.ndarray, fs: float) -> tuple[float, float]:
    """(dominant frequency Hz in the breathing band, fraction of the power above 1 Hz)."""
    s = principal(xy)
    p = np.abs(np.fft.rfft(s * np.hanning(len(s)))) ** 2
    f = np.fft.rfftfreq(len(s), 1 / fs)
    band = (f >= 0.1) & (f <= 1.0)  # breathing: 6 to 60 per minute
    if not np.any(band) or p[band].sum() <= 0:
        return float("nan"), float("nan")
    f0 = float(f[band][np.argmax(p[band])])
    return f0, float(p[f > 1.0].sum() / max(p[f > 0.05].sum(), 1e-300))


@dataclass(frozen=True)
class Breathing:
    """What the recording says about the breathing: a period, or why there is none."""

    found: bool
    hz: float  # NaN when not found
    periods: float  # how many periods the recording holds (0 when not found)
    power_above_1hz: float
    why_not: str = ""


def breathing(xy: np.ndarray, fs: float, duration_s: float, min_periods: float) -> Breathing:
    """Is there a breathing period, seen at least ``min_periods`` times?

    The motion is periodic when, one period on, it comes back (along the principal direction)
    to within 0.6 of its standard deviation (RMS): a ramp (a stepper), a still target (a breath
    hold) or noise do not, whatever their spectrum's largest bin says."""
    f0, hi = breathing_spectrum(xy, fs)
    s = principal(xy)
    if not math.isfinite(f0) or float(np.ptp(s)) < 0.5:
        return Breathing(False, float("nan"), 0.0, hi, "no motion to find a period in")
    lag = int(round(fs / f0))
    if lag >= len(s) - 2:
        return Breathing(False, float("nan"), 0.0, hi, f"the clip ({duration_s:.1f} s) is shorter than one period")
    back = float(np.sqrt(np.mean((s[lag:] - s[:-lag]) ** 2)) / max(float(s.std()), 1e-12))
    if back > 0.6:
        why = f"the motion does not repeat (one period on, it is {back:.2f} of its spread away)"
        return Breathing(False, float("nan"), 0.0, hi, why)
    periods = duration_s * f0
    if periods < min_periods:
        why = f"the clip is {duration_s:.1f} s: {periods:.1f} breathing periods (measured period {1 / f0:.1f} s), under {min_periods:g}"
        return Breathing(False, f0, periods, hi, why)
    return Breathing(True, f0, periods, hi)


def patch(img: np.ndarray, x: float, y: float, w: int, h: int) -> np.ndarray | None:
    """Sub-pixel float32 patch with top-left (x, y), or None when outside."""
    if x < 0 or y < 0 or x + w > img.shape[1] - 1 or y + h > img.shape[0] - 1:
        return None
    return cv2.getRectSubPix(img, (w, h), (x + (w - 1) / 2.0, y + (h - 1) / 2.0)).astype(np.float32)


def track_org(
    frames: list[np.ndarray],
    tpl: np.ndarray,
    origin: tuple[int, int],
    radius: int,
    mask: np.ndarray | None = None,
    min_score: float = 0.35,
    step_px: int = 6,
    snap_px: float = 1.5,
    f2f_score: float = 0.6,
    anchor_px: int = 6,
    anchor_score: float = 0.8,
) -> np.ndarray:
    """Step 1: track T_org (under ``mask``) through the frames: (N, 3) x, y, score.

    Matching T_org alone in a wide window jumps to look-alikes as soon as the target's
    appearance has drifted from the first frame's (NF3, out-of-plane motion). So each frame is
    first registered to the previous frame's patch in a small window around the
    constant-velocity prediction (``step_px`` plus the last step, at most ``radius``); then
    T_org is matched within +-``anchor_px`` of that and, where it matches well (``min_score``)
    and agrees to ``snap_px``, or matches strongly (``anchor_score``: the target looks as in the
    operator's frame again) anywhere in that window, its position is taken (drift correction:
    registration to the previous frame accumulates a bias, e.g. while a static shadow edge
    pulls it, which only T_org can take out again). A frame-to-frame match
    counts only at ``f2f_score`` or better; where it fails only a T_org match as strong
    re-anchors the trajectory. A frame where neither matches, or where the match sits at or the
    motion carries the target beyond the frame's edge, is an outlier (score 0 at the edge, else
    under ``min_score``); its row keeps the raw match but the next search does not follow it.
    """
    h, w = tpl.shape
    out = np.empty((len(frames), 3))
    x, y = float(origin[0]), float(origin[1])
    vx = vy = 0.0
    i_good = 0
    prev: np.ndarray | None = None  # the previous good frame's patch at the tracked position
    preps: dict[tuple[int, int], PreparedTemplate] = {}

    def match(img: np.ndarray, t: np.ndarray, org: bool, cx: float, cy: float, r: int) -> tuple[float, float, float]:
        box = search_box(min(max(cx, 0), img.shape[1] - w), min(max(cy, 0), img.shape[0] - h), r, img.shape, t.shape)
        assert box is not None  # the centre is clamped into the frame
        x0, y0, x1, y1 = box
        region = img[y0 : y1 + h, x0 : x1 + w]
        if org:
            pt = preps.get(region.shape)
            if pt is None:
                pt = preps[region.shape] = PreparedTemplate(t, mask, region.shape)
        else:
            pt = PreparedTemplate(t, mask, region.shape)
        px, py, sc = peak(pt.scores(region))
        return x0 + px, y0 + py, sc

    for i, img in enumerate(frames):
        if prev is None:
            nx, ny, sc = match(img, tpl, True, x, y, radius)
        else:
            r = int(min(radius, step_px + math.ceil(math.hypot(vx, vy))))
            fx, fy, fsc = match(img, prev, False, x + vx, y + vy, r)
            if fsc >= f2f_score:
                ox, oy, osc = match(img, tpl, True, fx, fy, anchor_px)
                near = math.hypot(ox - fx, oy - fy) <= snap_px
                if (osc >= min_score and near) or osc >= anchor_score:
                    nx, ny, sc = ox, oy, osc  # drift correction
                else:
                    nx, ny, sc = fx, fy, fsc
            else:  # the previous frame does not match (noise, contact loss): only a strong T_org match counts
                nx, ny, sc = match(img, tpl, True, x, y, r)
                if sc < f2f_score:
                    sc = min(sc, min_score - 1e-6)
            if not (0.5 <= x + vx <= img.shape[1] - w - 0.5 and 0.5 <= y + vy <= img.shape[0] - h - 0.5):
                sc = 0.0  # the motion carries the target out of the image: no position
        if not (0.5 <= nx <= img.shape[1] - w - 0.5 and 0.5 <= ny <= img.shape[0] - h - 0.5):
            sc = 0.0  # at the frame's edge: the target may be leaving the image
        out[i] = (nx, ny, sc)
        if sc < min_score:
            vx = vy = 0.0  # wait where the target was last seen, for it to come back
            continue
        if prev is not None:
            gap = i - i_good
            vx, vy = (nx - x) / gap, (ny - y) / gap
        x, y, i_good = nx, ny, i
        cut = patch(img, x, y, w, h)
        prev = tpl if cut is None else np.clip(cut, 0, 255).astype(np.uint8)
    return out


def clean_trajectory(
    raw: np.ndarray, min_score: float = 0.35, min_fraction: float = 0.5
) -> tuple[np.ndarray, np.ndarray] | None:
    """(positions with outliers interpolated, boolean good) from track_org's rows, or None when
    fewer than ``min_fraction`` of the frames (or 10) were matched: then there is no trajectory."""
    good = raw[:, 2] >= min_score
    if good.sum() < max(10, min_fraction * len(raw)):
        return None
    idx = np.arange(len(raw))
    xy = np.column_stack([np.interp(idx, idx[good], raw[good, j]) for j in range(2)])
    return xy, good


SHEAR_SIGMAS = 4.0  # two blocks' slopes must differ by more than this many standard errors to be a shear
PART_SIGMAS = 2.0  # ... and, given a shear, a block whose slope differs from the centre's by this many is masked


def _blocks(w: int, h: int, grid: int) -> tuple[int, int, list[tuple[int, int]]]:
    """Block size and top-left offsets of a grid x grid cover of a w x h template (centre block
    at index grid*grid // 2)."""
    bw, bh = max(6, w // 2), max(6, h // 2)
    xs = np.linspace(0, w - bw, grid).round().astype(int)
    ys = np.linspace(0, h - bh, grid).round().astype(int)
    return bw, bh, [(int(ox), int(oy)) for oy in ys for ox in xs]


def block_motion(
    frames: list[np.ndarray], ml: np.ndarray, good: np.ndarray, w: int, h: int, shadow_ratio: float, grid: int = 3
) -> tuple[float, np.ndarray]:
    """How far the ROI's parts move relative to the whole over a breath.

    Returns (the largest separation of two blocks, px peak-to-peak, and each block's
    separation from the centre block: 0 within ``PART_SIGMAS`` standard errors of it, NaN
    where not measured), over a ``grid`` x ``grid`` cover of overlapping half-size blocks.
    Each block is registered frame to frame (+-3 px around where the whole's trajectory puts
    it); its step relative to the whole's is
    regressed (with an intercept, for a constant registration bias) on the whole's step along
    the principal direction (a linear shear makes the two proportional), and a difference of
    two slopes times the excursion is a separation. The ROI has a shear only when two blocks
    separate beyond ``SHEAR_SIGMAS`` standard errors (:func:`_separation`: registration noise
    is not shear), each pair judged on the difference of its two blocks' steps in the frames
    both were registered in; a block is then apart from the centre beyond ``PART_SIGMAS``
    (a lower bar: see the code). Steps that hardly vary give no slope. Steps, not accumulated
    offsets, keep registration drift out. A block touching an acoustic shadow (widened by the
    blur and the search) is skipped in that frame: a shadow's edge stands still while the
    tissue moves, and step 2, not this check, deals with it."""
    bw, bh, offs = _blocks(w, h, grid)
    sdir = principal(ml)
    r = 3
    rows: list[list[tuple[int, float, float, float]]] = [[] for _ in offs]  # (frame, whole's step, dx, dy)
    shadow_prev = None
    for i in range(1, len(frames)):
        img = frames[i]
        shadow = cv2.blur(img, (7, 7)).astype(np.float32) < shadow_ratio * float(np.median(img))
        shadow = cv2.dilate(shadow.astype(np.uint8), np.ones((2 * r + 7, 2 * r + 7), np.uint8)).astype(np.float32)
        if not (good[i] and good[i - 1]) or shadow_prev is None:
            shadow_prev = shadow
            continue
        for q, (ox, oy) in enumerate(offs):
            sp = patch(shadow_prev, ml[i - 1, 0] + ox, ml[i - 1, 1] + oy, bw, bh)
            prev = patch(frames[i - 1], ml[i - 1, 0] + ox, ml[i - 1, 1] + oy, bw, bh)
            cx, cy = ml[i, 0] + ox, ml[i, 1] + oy
            x0, y0 = int(round(cx)) - r, int(round(cy)) - r
            if (
                sp is None
                or sp.max() > 0.0
                or prev is None
                or float(prev.std()) < 1.0
                or x0 < 0
                or y0 < 0
                or x0 + 2 * r + bw > img.shape[1]
                or y0 + 2 * r + bh > img.shape[0]
            ):
                continue
            region = img[y0 : y0 + 2 * r + bh, x0 : x0 + 2 * r + bw].astype(np.float32)
            px, py, score = peak(cv2.matchTemplate(region, prev, cv2.TM_CCOEFF_NORMED))
            if score >= 0.5:
                rows[q].append((i, sdir[i] - sdir[i - 1], x0 + px - cx, y0 + py - cy))
        shadow_prev = shadow
    fits = [_slope(np.asarray(rq, dtype=float).reshape(-1, 4)[:, 1:]) for rq in rows]
    measured = [f is not None for f in fits]
    excursion = float(np.ptp(sdir))
    by_frame = [{int(r[0]): r[1:] for r in rq} for rq in rows]

    def apart(i: int, j: int, k: float) -> float:
        if not (measured[i] and measured[j]):
            return math.nan
        return _pair_separation(by_frame[i], by_frame[j], k) * excursion

    # each block's separation from the centre block, on a lower bar: once the ROI has a shear,
    # a block that may move apart is masked (the template loses pixels, not its reference: on
    # an interface, a part grown by the blocks within 4 errors of the centre was a band along
    # it, trusted 4.8 mm off)
    fc = fits[len(offs) // 2]
    from_centre = np.array(
        [
            math.nan
            if f is None or fc is None
            else excursion * _separation(f[0] - fc[0], np.hypot(f[1], fc[1]), PART_SIGMAS)
            for f in fits
        ]
    )
    ok = [q for q in range(len(offs)) if measured[q]]
    seps = [apart(i, j, SHEAR_SIGMAS) for n, i in enumerate(ok) for j in ok[n + 1 :]]
    seps = [v for v in seps if math.isfinite(v)]
    return (max(seps) if seps else 0.0), from_centre


def _slope(a: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The regression of rows ``a`` (N, 3: the whole's step, then the x and y it is regressed
    against) on the step, with an intercept: (slope per axis, its standard error), or None
    for under 20 rows or steps that hardly vary (a stepper's constant speed cannot tell a
    slope from a constant per-step registration bias)."""
    if len(a) < 20:
        return None
    st = a[:, 0] - a[:, 0].mean()
    if not float(st.std()) > 0.5 * float(np.sqrt((a[:, 0] ** 2).mean())):
        return None
    dev = a[:, 1:] - a[:, 1:].mean(axis=0)
    sxx = float((st**2).sum())
    slope = (dev * st[:, None]).sum(axis=0) / sxx
    resid = dev - st[:, None] * slope
    return slope, np.sqrt((resid**2).sum(axis=0) / (len(a) - 2) / sxx)


def _pair_separation(a: dict[int, tuple], b: dict[int, tuple], k: float) -> float:
    """How far two blocks' slopes differ, from the difference of their steps in the frames
    both were registered in (the whole's own tracking noise, which every block's step is
    measured against, cancels in it, so it does not widen the error): the slope of that
    difference (:func:`_separation`), NaN where it cannot be measured."""
    common = sorted(a.keys() & b.keys())
    rows = np.array([(a[i][0], a[i][1] - b[i][1], a[i][2] - b[i][2]) for i in common], dtype=float)
    fit = _slope(rows.reshape(-1, 3))
    if fit is None:
        return math.nan
    return _separation(fit[0], fit[1], k)


def _separation(d: np.ndarray, se: np.ndarray, k: float = SHEAR_SIGMAS) -> float:
    """The length of a slope difference ``d`` (per axis), or 0 when it is within ``k``
    standard errors ``se`` of it (``hypot`` of the per-axis differences in standard errors): a
    difference the registration's noise explains is no shear. An error that is not finite
    cannot clear it: the difference then counts as measured.

    A slope times the excursion is a separation, so a slope's noise is multiplied by the
    excursion too: on a freehand sweep (145 px) two wire-echo blocks whose slopes differ by
    0.2 +- 0.06 read as 29 px of shear in a rigid wire, while a sliding wall's blocks differ by
    10 to 30 standard errors. NaN where the difference is not finite."""
    d = np.asarray(d, float)
    se = np.asarray(se, float)
    if not np.all(np.isfinite(d)):
        return math.nan
    length = float(np.hypot(*d))
    if not np.all(np.isfinite(se)):
        return length
    z = float(np.hypot(*(d / np.maximum(se, 1e-12))))
    return length if z > k else 0.0


def centre_part(w: int, h: int, from_centre: np.ndarray, limit_px: float, grid: int = 3) -> np.ndarray:
    """The pixels (bool h x w) of the blocks that move with the centre block (within
    ``limit_px``), each pixel judged by the block whose centre is nearest; a block that could
    not be measured keeps its pixels."""
    bw, bh, offs = _blocks(w, h, grid)
    centres = np.array([(ox + (bw - 1) / 2, oy + (bh - 1) / 2) for ox, oy in offs])
    yy, xx = np.mgrid[0:h, 0:w]
    d2 = (xx[..., None] - centres[:, 0]) ** 2 + (yy[..., None] - centres[:, 1]) ** 2
    nearest = np.argmin(d2, axis=2)
    moves_apart = np.nan_to_num(from_centre, nan=0.0) > limit_px
    return ~moves_apart[nearest]
