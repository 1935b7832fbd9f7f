"""The NIUTS robust template (paper section III), built from a pre-operative recording.

Step 1  track the original template T_org (cut at the ROI of the first frame) through the
        recording (>= 3 breathing periods, checked), low-pass the raw trajectory (3 Hz,
        zero-phase) into the maximum-likelihood trajectory; the cut-off is checked against the
        measured breathing spectrum (the power above the cut-off must be small).
Step 2  acoustic shadows: in every frame, pixels much darker than the frame's tissue (local
        mean below ``shadow_ratio`` x the frame's median) are shadow; the template pixels that
        fall in a shadow in more than ``shadow_fraction`` of the frames, following the
        trajectory (the motion area over the periods), are removed.
Step 3  texture change: v_i = |f_i - T| for the patch f_i at the trajectory's position in frame
        i; v_a is their mean (eq. 6-7). Pixels with v_a above v_th are removed, where
        v_th = median(v_a) + 2 * 1.4826 * MAD(v_a) (an outlier rule on the template's own
        statistics, so it is not tuned per sequence), but never so low that fewer than half of
        the pixels remain.

The result is saved with :func:`save` as one ``.npz`` with a format version: the template,
its mask, the trajectories (raw and maximum likelihood, with times), and every parameter.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from niuts_daemon.errors import NiutsError
from niuts_daemon.tracking.ncc import PreparedTemplate, peak

FORMAT_VERSION = 2


class TemplateError(NiutsError):
    """A template cannot be built from this recording, or a template file is unusable."""


@dataclass(frozen=True)
class BuildParams:
    """Parameters of the build; the defaults are the paper's and the documented rules'."""

    method: str = "robust"  # "robust" or "plain" (T_org, no mask)
    cutoff_hz: float = 3.0
    min_periods: float = 3.0
    search_radius_px: int = 40
    shadow_ratio: float = 0.35
    shadow_fraction: float = 0.05
    mad_k: float = 2.0
    min_keep: float = 0.5
    bank_size: int = 6
    bank_min_score: float = 0.6  # a bank entry is cut only from frames where T_org matched this well
    max_internal_px: float = 3.0  # refuse an ROI whose parts move apart by more than this over a breath
    max_edge_fraction: float = 0.05  # refuse a target that the breathing carries out of the image more often


@dataclass(frozen=True)
class Template:
    """A (robust) template with its mask and the pre-operative trajectory."""

    image: np.ndarray  # uint8 h x w
    mask: np.ndarray  # uint8 h x w, 1 = used
    roi: tuple[int, int, int, int]
    method: str
    t: np.ndarray  # s, per pre-operative frame
    raw_xy: np.ndarray  # top-left positions tracked with T_org (px)
    ml_xy: np.ndarray  # maximum-likelihood trajectory (px)
    params: dict = field(default_factory=dict)
    bank: np.ndarray | None = None  # (K, h, w) uint8: the target at K breathing phases
    bank_masks: np.ndarray | None = None  # (K, h, w) uint8

    def entries(self) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """(image, mask) pairs to match: the phase bank when there is one, else T (masked)."""
        if self.bank is not None and len(self.bank):
            return [(self.bank[k], self.bank_masks[k]) for k in range(len(self.bank))]
        return [(self.image, None if self.method == "plain" else self.mask)]

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]


def _biquad_lowpass(fc: float, fs: float):
    """Coefficients of a 2nd-order Butterworth low-pass (bilinear transform)."""
    k = math.tan(math.pi * fc / fs)
    q = 1 / math.sqrt(2)
    norm = 1 / (1 + k / q + k * k)
    b = np.array([k * k * norm, 2 * k * k * norm, k * k * norm])
    a = np.array([1.0, 2 * (k * k - 1) * norm, (1 - k / q + k * k) * norm])
    return b, a


def _lfilter(b, a, x):
    y = np.zeros_like(x)
    for i in range(len(x)):
        y[i] = b[0] * x[i] + (b[1] * x[i - 1] if i > 0 else b[1] * x[0]) + (b[2] * x[i - 2] if i > 1 else b[2] * x[0])
        y[i] -= (a[1] * y[i - 1] if i > 0 else a[1] * x[0]) + (a[2] * y[i - 2] if i > 1 else a[2] * x[0])
    return y


def lowpass(x: np.ndarray, fc: float, fs: float) -> np.ndarray:
    """Zero-phase (forward-backward) Butterworth low-pass of each column, reflect-padded."""
    if fc >= 0.5 * fs:
        return x.copy()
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


def breathing_spectrum(xy: np.ndarray, fs: float) -> tuple[float, float]:
    """(dominant frequency Hz, fraction of the power above 1 Hz) of a trajectory."""
    z = xy - xy.mean(axis=0)
    # the principal direction of the motion
    _, _, vt = np.linalg.svd(z, full_matrices=False)
    s = z @ vt[0]
    p = np.abs(np.fft.rfft(s * np.hanning(len(s)))) ** 2
    f = np.fft.rfftfreq(len(s), 1 / fs)
    band = (f >= 0.1) & (f <= 1.0)  # breathing: 6 to 60 per minute
    if not np.any(band) or p[band].sum() <= 0:
        return float("nan"), float("nan")
    f0 = float(f[band][np.argmax(p[band])])
    return f0, float(p[f > 1.0].sum() / p[f > 0.05].sum())


def _patch(img: np.ndarray, x: float, y: float, w: int, h: int) -> np.ndarray | None:
    """Sub-pixel patch with top-left (x, y), or None when outside."""
    if x < 0 or y < 0 or x + w > img.shape[1] - 1 or y + h > img.shape[0] - 1:
        return None
    return cv2.getRectSubPix(img, (w, h), (x + (w - 1) / 2.0, y + (h - 1) / 2.0)).astype(np.float32)


def track_plain(
    frames: list[np.ndarray],
    tpl: np.ndarray,
    origin: tuple[int, int],
    radius: int,
    min_score: float = 0.35,
    step_px: int = 6,
    snap_px: float = 1.5,
    f2f_score: float = 0.6,
) -> np.ndarray:
    """Step 1: track T_org through the frames: (N, 3) x, y, score.

    Matching T_org alone in a wide window jumps to look-alikes as soon as the target's
    appearance has drifted from the first frame's (NF3, out-of-plane motion), and a trajectory
    with jumps spoils every later step. So each frame is first registered to the previous
    frame's patch (appearance changes little in one frame period), in a small window around
    the constant-velocity prediction (``step_px`` plus the last step, at most ``radius``); then
    T_org is matched within +-3 px of that and, where it matches well (``min_score``) and
    agrees to ``snap_px``, its position is taken: the drift correction of Matthews, Ishikawa &
    Baker, "The template update problem" (PAMI 2004). The score is the chosen match's; a
    frame-to-frame match counts only at ``f2f_score`` or better (one frame period apart, the
    same tissue correlates far better than that), and where it fails only a T_org match as
    strong as that re-anchors the trajectory. A frame where neither matches, where the
    motion carries the target beyond the frame's edge, or where the match sits at the frame's edge (the target leaving the
    image: the clipped window would hold a look-alike), is an outlier (score 0 or under
    ``min_score``); its row keeps the raw match but the next search does not follow it. Outliers are interpolated in :func:`clean_trajectory`.
    """
    h, w = tpl.shape
    out = np.empty((len(frames), 3))
    x, y = float(origin[0]), float(origin[1])
    vx = vy = 0.0
    i_good = 0
    prev = None  # the previous good frame's patch at the tracked position
    preps: dict = {}

    def match(img, t, key, cx, cy, r):
        x0 = int(np.clip(round(cx) - r, 0, img.shape[1] - w))
        y0 = int(np.clip(round(cy) - r, 0, img.shape[0] - h))
        x1 = int(np.clip(round(cx) + r, 0, img.shape[1] - w))
        y1 = int(np.clip(round(cy) + r, 0, img.shape[0] - h))
        region = img[y0 : y1 + h, x0 : x1 + w]
        if key == "f2f":
            pt = PreparedTemplate(t, None, region.shape)
        else:
            pt = preps.get(region.shape)
            if pt is None:
                pt = preps[region.shape] = PreparedTemplate(t, None, region.shape)
        px, py, sc = peak(pt.scores(region))
        return x0 + px, y0 + py, sc

    for i, img in enumerate(frames):
        if prev is None:
            nx, ny, sc = match(img, tpl, "org", x, y, radius)
        else:
            r = int(min(radius, step_px + math.ceil(math.hypot(vx, vy))))
            fx, fy, fsc = match(img, prev, "f2f", x + vx, y + vy, r)
            if fsc >= f2f_score:
                ox, oy, osc = match(img, tpl, "org", fx, fy, 3)
                if osc >= min_score and math.hypot(ox - fx, oy - fy) <= snap_px:
                    nx, ny, sc = ox, oy, osc  # drift correction
                else:
                    nx, ny, sc = fx, fy, fsc
            else:  # the previous frame does not match (noise, contact loss): only a strong T_org match counts
                nx, ny, sc = match(img, tpl, "org", x, y, r)
                if sc < f2f_score:
                    sc = min(sc, min_score - 1e-6)  # an outlier frame
            if not (0.5 <= x + vx <= img.shape[1] - w - 0.5 and 0.5 <= y + vy <= img.shape[0] - h - 0.5):
                sc = 0.0  # the motion carries the target out of the image: no position
        if not (0.5 <= nx <= img.shape[1] - w - 0.5 and 0.5 <= ny <= img.shape[0] - h - 0.5):
            sc = 0.0  # at the frame's edge: the target may be leaving the image; not a position
        out[i] = (nx, ny, sc)
        if sc < min_score:
            vx = vy = 0.0  # wait where the target was last seen, for it to come back
        else:
            if prev is not None:
                gap = i - i_good
                vx, vy = (nx - x) / gap, (ny - y) / gap
            x, y, i_good = nx, ny, i
            prev = _patch(img, x, y, w, h)
            if prev is None:  # at the frame's edge: fall back to T_org
                prev = tpl
            prev = np.clip(prev, 0, 255).astype(np.uint8) if prev is not tpl else tpl
    return out


def internal_motion(
    frames: list[np.ndarray], ml: np.ndarray, good: np.ndarray, w: int, h: int, shadow_ratio: float = 0.35
) -> float:
    """How far the ROI's quadrants move relative to the whole over a breath (px, peak-to-peak).

    A template over a shear zone (the abdominal wall sliding over the liver, an organ capsule)
    has no single motion: its match follows the brightest part, not the point the operator
    meant. Each quadrant is registered frame to frame (+-3 px around where the whole
    template's trajectory puts it); its step relative to the whole's step is regressed on the
    whole's step along the principal breathing direction (a linear shear makes the two
    proportional), and the largest difference between two quadrants' slopes, times the
    breathing excursion, is the internal motion. Working on steps, not on accumulated offsets,
    keeps registration drift out, and lets a frame where a quadrant cannot be measured simply
    drop out. A quadrant touching an acoustic shadow (step 2's rule, widened by the blur and
    the search) is skipped in that frame: a shadow's edge stands still while the tissue moves,
    and step 2, not this check, deals with it."""
    hw, hh = max(6, w // 2), max(6, h // 2)
    offs = [(0, 0), (w - hw, 0), (0, h - hh), (w - hw, h - hh)]
    n = len(frames)
    z = ml - ml.mean(axis=0)
    _, _, vt = np.linalg.svd(z, full_matrices=False)
    sdir = z @ vt[0]
    r = 3
    rows: list[list[tuple[float, float, float]]] = [[] for _ in offs]  # (whole's step, rel dx, rel dy)
    shadow_prev = None
    for i in range(1, n):
        shadow = cv2.blur(frames[i], (7, 7)).astype(np.float32) < shadow_ratio * float(np.median(frames[i]))
        shadow = cv2.dilate(shadow.astype(np.uint8), np.ones((2 * r + 7, 2 * r + 7), np.uint8))
        if not (good[i] and good[i - 1]) or shadow_prev is None:
            shadow_prev = shadow
            continue
        img = frames[i]
        for q, (ox, oy) in enumerate(offs):
            sp = _patch(shadow_prev.astype(np.float32), ml[i - 1, 0] + ox, ml[i - 1, 1] + oy, hw, hh)
            prev = _patch(frames[i - 1], ml[i - 1, 0] + ox, ml[i - 1, 1] + oy, hw, hh)
            cx, cy = ml[i, 0] + ox, ml[i, 1] + oy
            x0, y0 = int(round(cx)) - r, int(round(cy)) - r
            if (
                sp is None
                or sp.max() > 0.0
                or prev is None
                or float(prev.std()) < 1.0
                or x0 < 0
                or y0 < 0
                or x0 + 2 * r + hw > img.shape[1]
                or y0 + 2 * r + hh > img.shape[0]
            ):
                continue
            region = img[y0 : y0 + 2 * r + hh, x0 : x0 + 2 * r + hw].astype(np.float32)
            px, py, score = peak(cv2.matchTemplate(region, prev, cv2.TM_CCOEFF_NORMED))
            if score >= 0.5:
                rows[q].append((sdir[i] - sdir[i - 1], x0 + px - cx, y0 + py - cy))
        shadow_prev = shadow
    slopes = []
    for rq in rows:
        a = np.asarray(rq)
        if len(a) < 20 or float((a[:, 0] ** 2).sum()) <= 0:
            continue
        slopes.append((a[:, 1:] * a[:, :1]).sum(axis=0) / float((a[:, 0] ** 2).sum()))  # least squares through 0
    if len(slopes) < 2:
        return 0.0
    spread = max(
        float(np.hypot(*(slopes[i] - slopes[j]))) for i in range(len(slopes)) for j in range(i + 1, len(slopes))
    )
    return spread * float(np.ptp(sdir))


def clean_trajectory(raw: np.ndarray, min_score: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    """(positions with outliers interpolated, boolean good) from track_plain's rows."""
    good = raw[:, 2] >= min_score
    if good.sum() < max(10, 0.5 * len(raw)):
        edge = int((raw[:, 2] == 0.0).sum())
        why = (
            f" ({edge} of them at or beyond the frame's edge: the breathing carries the target out of "
            "the image; move the probe or the ROI)"
            if edge
            else ": choose a more distinctive ROI"
        )
        raise TemplateError(
            f"the original template is lost in {int((~good).sum())} of {len(raw)} pre-operative frames{why}"
        )
    idx = np.arange(len(raw))
    xy = np.column_stack([np.interp(idx, idx[good], raw[good, j]) for j in range(2)])
    return xy, good


def build(
    frames: list[np.ndarray], t: np.ndarray, roi: tuple[int, int, int, int], p: BuildParams = BuildParams()
) -> Template:
    """Build a template from pre-operative frames (grey uint8) with capture times t (s)."""
    if p.method not in ("robust", "plain"):
        raise TemplateError(f"unknown method {p.method!r} (robust or plain)")
    if len(frames) < 10:
        raise TemplateError(f"{len(frames)} frames: a pre-operative recording needs many more")
    x, y, w, h = roi
    img0 = frames[0]
    if x < 0 or y < 0 or w < 8 or h < 8 or x + w > img0.shape[1] or y + h > img0.shape[0]:
        raise TemplateError(
            f"ROI {roi} is not inside the {img0.shape[1]}x{img0.shape[0]} first frame (or is under 8x8)"
        )
    t_org = np.ascontiguousarray(img0[y : y + h, x : x + w])
    if float(t_org.std()) < 1.0:
        raise TemplateError(f"ROI {roi} is (nearly) constant in the first frame: nothing to track")
    t = np.asarray(t, dtype=float)
    fs = 1.0 / float(np.median(np.diff(t)))
    raw = track_plain(frames, t_org, (x, y), p.search_radius_px)
    edge = float(np.mean(raw[:, 2] == 0.0))
    if edge > p.max_edge_fraction:
        raise TemplateError(
            f"the breathing carries the target out of the image in {edge * 100:.0f} % of the "
            f"pre-operative frames (limit {p.max_edge_fraction * 100:.0f} %): move the probe or the ROI"
        )
    raw_xy, good = clean_trajectory(raw)
    f0, above_1hz = breathing_spectrum(raw_xy, fs)
    duration = float(t[-1] - t[0])
    params = {
        **asdict(p),
        "fps": fs,
        "breathing_hz": f0,
        "power_above_1hz": above_1hz,
        "duration_s": duration,
        "outlier_frames": int((~good).sum()),
    }
    if not math.isfinite(f0) or duration < p.min_periods / f0:
        raise TemplateError(
            f"the recording is {duration:.1f} s: under {p.min_periods:g} breathing periods "
            f"(measured period {1 / f0 if f0 else float('inf'):.1f} s)"
        )
    if p.cutoff_hz < 3 * f0:
        raise TemplateError(f"cut-off {p.cutoff_hz} Hz is too close to the breathing frequency {f0:.2f} Hz")
    ml = lowpass(raw_xy, p.cutoff_hz, fs)
    internal = internal_motion(frames, ml, good, w, h, p.shadow_ratio)
    params.update(internal_motion_px=internal)
    if internal > p.max_internal_px:
        raise TemplateError(
            f"ROI {roi} straddles tissues that move differently: its parts move "
            f"{internal:.1f} px apart over a breath (limit {p.max_internal_px:g} px); "
            "there is no one target position to follow: draw the ROI on one tissue"
        )
    mask = np.ones((h, w), np.uint8)
    if p.method == "robust":
        shadow_count = np.zeros((h, w), np.float64)
        va = np.zeros((h, w), np.float64)
        used = 0
        tf = t_org.astype(np.float32)
        for img, (mx, my), ok in zip(frames, ml, good):
            patch = _patch(img, mx, my, w, h)
            if patch is None or not ok:
                continue
            local = cv2.blur(img, (7, 7))
            shadow = local.astype(np.float32) < p.shadow_ratio * float(np.median(img))
            sp = _patch(shadow.astype(np.float32), mx, my, w, h)
            shadow_count += sp > 0.5
            va += np.abs(patch - tf)
            used += 1
        if used < 10:
            raise TemplateError("the trajectory leaves the frame: too few frames to build the robust template")
        shadow_mask = (shadow_count / used) > p.shadow_fraction
        va /= used
        keep = ~shadow_mask
        vals = va[keep] if keep.any() else va.ravel()
        med = float(np.median(vals))
        mad = float(np.median(np.abs(vals - med))) * 1.4826
        v_th = med + p.mad_k * mad
        floor_th = float(np.quantile(vals, 1 - p.min_keep * keep.mean())) if keep.any() else v_th
        v_th = max(v_th, floor_th)
        keep &= va <= v_th
        if keep.sum() < max(16, 0.1 * w * h):
            raise TemplateError(f"the robust template keeps only {int(keep.sum())} of {w * h} pixels")
        mask = keep.astype(np.uint8)
        params.update(v_th=v_th, shadow_pixels=int(shadow_mask.sum()), kept_fraction=float(keep.mean()))
        well = raw[:, 2] >= p.bank_min_score  # bank entries only where T_org matched well
        bank, bank_masks = phase_bank(frames, ml, well, t_org, mask, shadow_mask, p)
        params.update(bank_size=len(bank))
        return Template(
            t_org, mask, tuple(int(v) for v in roi), p.method, t - t[0], raw_xy, ml, params, bank, bank_masks
        )
    return Template(t_org, mask, tuple(int(v) for v in roi), p.method, t - t[0], raw_xy, ml, params)


def phase_bank(
    frames,
    ml: np.ndarray,
    good: np.ndarray,
    t_org: np.ndarray,
    mask: np.ndarray,
    shadow_mask: np.ndarray,
    p: BuildParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Beyond the paper: the target's appearance changes along the breathing cycle (NF3), so
    one template cannot fit every phase. Split the maximum-likelihood trajectory into
    ``p.bank_size`` bins along its principal direction; each bin's template is the target cut
    at the trajectory from the bin's most typical frame, its mask the shadow mask plus step 3
    computed within the bin. Only frames where T_org matched well (``good``) are used: an entry
    cut where the trajectory was off would carry that offset into every later match. Entry 0 is
    always T_org with its mask."""
    h, w = t_org.shape
    z = ml - ml.mean(axis=0)
    _, _, vt = np.linalg.svd(z, full_matrices=False)
    s = z @ vt[0]
    edges = np.quantile(s[good], np.linspace(0, 1, p.bank_size + 1))
    images, masks = [t_org.copy()], [mask.copy()]
    for k in range(p.bank_size):
        sel = np.nonzero(good & (s >= edges[k]) & (s <= edges[k + 1]))[0]
        patches = [q for q in (_patch(frames[i], *ml[i], w, h) for i in sel) if q is not None]
        if len(patches) < 3:
            continue
        stack = np.stack(patches)
        med = np.median(stack, axis=0)
        rep = stack[int(np.argmin(np.abs(stack - med).mean(axis=(1, 2))))]  # the most typical frame
        va = np.abs(stack - rep).mean(axis=0)
        keep = ~shadow_mask
        vals = va[keep] if keep.any() else va.ravel()
        m0 = float(np.median(vals))
        th = max(m0 + p.mad_k * 1.4826 * float(np.median(np.abs(vals - m0))), float(np.quantile(vals, 1 - p.min_keep)))
        keep &= va <= th
        if keep.sum() < max(16, 0.1 * w * h) or float(rep[keep].std()) < 1.0:
            continue
        images.append(np.clip(rep, 0, 255).astype(np.uint8))
        masks.append(keep.astype(np.uint8))
    return np.stack(images), np.stack(masks)


def save(tpl: Template, path: str | Path) -> None:
    """One .npz with a format version; loadable with :func:`load`."""
    np.savez_compressed(
        path,
        format_version=FORMAT_VERSION,
        image=tpl.image,
        mask=tpl.mask,
        roi=np.asarray(tpl.roi),
        method=tpl.method,
        t=tpl.t,
        raw_xy=tpl.raw_xy,
        ml_xy=tpl.ml_xy,
        params=json.dumps(tpl.params),
        bank=tpl.bank if tpl.bank is not None else np.zeros((0, *tpl.image.shape), np.uint8),
        bank_masks=tpl.bank_masks if tpl.bank_masks is not None else np.zeros((0, *tpl.image.shape), np.uint8),
    )


def load(path: str | Path) -> Template:
    """Read a template file; a wrong or missing field is a TemplateError naming the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise TemplateError(f"{path}: template format {version}, this program reads {FORMAT_VERSION}")
            tpl = Template(
                z["image"].astype(np.uint8),
                z["mask"].astype(np.uint8),
                tuple(int(v) for v in z["roi"]),
                str(z["method"]),
                z["t"],
                z["raw_xy"],
                z["ml_xy"],
                json.loads(str(z["params"])),
                z["bank"].astype(np.uint8),
                z["bank_masks"].astype(np.uint8),
            )
    except TemplateError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise TemplateError(f"{path}: not a template file ({exc})") from None
    if tpl.image.shape != tpl.mask.shape:
        raise TemplateError(f"{path}: mask shape {tpl.mask.shape} != template {tpl.image.shape}")
    return tpl
