"""The NIUTS robust template (paper section III), built from a pre-operative recording.

Step 1  track the original template T_org (cut at the ROI of the first frame, the operator's
        frame) through the recording and low-pass the trajectory (3 Hz, zero-phase) into the
        maximum-likelihood trajectory (:mod:`niuts_daemon.tracking.trajectory`).
Step 2  acoustic shadows: pixels much darker than the frame's tissue (local mean below
        ``shadow_ratio`` x the frame's median) are shadow; the template pixels that fall in a
        shadow in more than ``shadow_fraction`` of the frames, along the trajectory, are removed.
Step 3  texture change: v_a = mean |f_i - T| over the frames' patches along the trajectory
        (eq. 6-7); pixels with v_a above v_th = median(v_a) + 2 * 1.4826 * MAD(v_a) are
        removed, keeping at least half of the pixels.

The build **degrades, it does not refuse**: a recording without a breathing period (a phantom
on a stepper, a breath hold, a short clip) still gets steps 2-3 along its measured trajectory,
and the diagnostics say which checks could not be made; an ROI straddling tissues that move
differently is built on the part holding the ROI's centre, with a warning naming the shear.
Refused (:class:`TemplateError`) is only what cannot be built: a bad ROI, too few frames, a
target that leaves the image (or cannot be matched) in most frames, and an ROI so deep in a
shear that under half of it moves with its centre (it lies on the sliding interface itself:
tracked, its bias grows with the breath, a trusted wrong position).

Every entry (T_org with its mask, each phase-bank entry) must register to T_org at the
operator's frame within ``max_reference_px``; one that does not would carry a shifted
reference point into every match, and is dropped. ``method = "plain"`` is the paper's
conventional template: T_org from the first frame, nothing else run, always built.

:func:`save` writes one ``.npz`` with a format version; ``params["diagnostics"]`` holds the
build's report (the ``--json`` of ``niuts template build``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from niuts_daemon.errors import NiutsError
from niuts_daemon.tracking import trajectory as tj
from niuts_daemon.tracking.ncc import PreparedTemplate, peak, refine, search_box

FORMAT_VERSION = 2


class TemplateError(NiutsError):
    """A template cannot be built from this recording, or a template file is unusable."""


@dataclass(frozen=True)
class BuildParams:
    """Parameters of the build; the defaults are the paper's and the documented rules'."""

    method: str = "robust"  # "robust" or "plain" (T_org, no mask, no checks)
    cutoff_hz: float = 3.0
    min_periods: float = 3.0
    min_frames: int = 10
    search_radius_px: int = 40
    shadow_ratio: float = 0.35
    shadow_fraction: float = 0.05
    mad_k: float = 2.0
    min_keep: float = 0.5
    min_energy: float = 0.5  # ... and the kept pixels must hold this much of the template's contrast energy
    bank_size: int = 6
    bank_min_score: float = 0.6  # a bank entry is cut only from frames where T_org matched this well
    max_internal_px: float = 3.0  # parts moving apart by more than this over a breath: a shear
    min_part: float = 0.5  # ... built on the part moving with the ROI's centre when it is this much of the ROI
    max_edge_fraction: float = 0.5  # refuse a target out of the image in more of the frames than this
    # refuse a target T_org matches in fewer of the frames than this; under half, it is built on
    # the frames it matches, with a warning (a plane the breathing crosses: the target is in it
    # only part of each breath while the robot stays at home)
    min_matched_fraction: float = 0.2
    max_reference_px: float = 0.5  # an entry must register to T_org at the operator's frame this well


@dataclass(frozen=True)
class BuiltTemplate:
    """A built template (robust or plain) with its mask, phase bank and pre-operative trajectory."""

    image: np.ndarray  # uint8 h x w: T_org
    mask: np.ndarray  # uint8 h x w, 1 = used
    roi: tuple[int, int, int, int]
    method: str
    t: np.ndarray  # s, per pre-operative frame (empty for plain)
    raw_xy: np.ndarray  # top-left positions tracked with T_org (px)
    ml_xy: np.ndarray  # maximum-likelihood trajectory (px)
    params: dict = field(default_factory=dict)
    bank: np.ndarray | None = None  # (K, h, w) uint8: the target at K breathing phases
    bank_masks: np.ndarray | None = None  # (K, h, w) uint8
    bank_offsets: np.ndarray | None = (
        None  # (K, 2) px: where each entry registers at the operator's frame, from the ROI
    )

    def entries(self) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """(image, mask) pairs to match: the phase bank when there is one, else T (masked)."""
        if self.bank is not None and self.bank_masks is not None and len(self.bank):
            return [(self.bank[k], self.bank_masks[k]) for k in range(len(self.bank))]
        return [(self.image, None if self.method == "plain" else self.mask)]

    def entry_offsets(self) -> list[tuple[float, float]]:
        """Per entry of :meth:`entries`, the (dx, dy) px its match is off the target's reference
        point (measured at the operator's frame): subtracted from each of its matches, so that
        every entry puts the same tissue at the same place. Zero where nothing was measured."""
        n = len(self.entries())
        o = self.bank_offsets
        if o is None or len(o) != n or self.bank is None or not len(self.bank):
            return [(0.0, 0.0)] * n
        return [(float(a), float(b)) for a, b in o]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in px."""
        return self.image.shape[1], self.image.shape[0]

    @property
    def diagnostics(self) -> dict[str, Any]:
        """The build's report (JSON-ready); empty for files written before it existed."""
        return dict(self.params.get("diagnostics", {}))


REST_MATCH = 0.5  # a frame's ROI content "recurs" in another frame at this normalised correlation or more
REST_WINDOW = 0.25  # the reference frame is sought in the clip's first quarter (the build keeps the rest)


@dataclass(frozen=True)
class RestFrame:
    """The clip's reference frame: where every plane's T_org is cut."""

    frame: int
    t_s: float  # its time from the clip's first frame
    recurrence: list[float]  # per plane: the fraction of the clip's frames its ROI content recurs in
    first_frame_recurrence: list[float]  # the same for the clip's first frame (what it replaced)


def rest_frame(planes: list[np.ndarray], t: np.ndarray, rois: list[tuple[int, int, int, int]]) -> RestFrame:
    """The frame of the clip's first quarter at which the ROIs' content recurs most often over
    the clip, summed over the planes: the breathing's rest (end-exhale, where it dwells; Lujan's
    cos^2n): the tissue under each ROI then is the tissue under it most of the time.

    The operator's ROIs mark where the target is; the clip starts whenever the operator asks, at
    any phase. Cut at end-inhale, T_org is tissue the ROI holds only for an instant each breath,
    and a plane the breathing crosses (the target in it a fifth of each breath) sees it in too
    few frames to build on: the build was refused on such a patient in four starts of ten. The
    ROI's patch at a fixed place is compared with every frame's (normalised correlation, no
    search): a frame whose patch matches many others holds the tissue at rest. A still clip
    keeps its first frame (every frame ties; the earliest of the best wins)."""
    n = min(len(f) for f in planes)
    if n == 0 or len(t) < n:
        return RestFrame(0, 0.0, [0.0] * len(planes), [0.0] * len(planes))
    last = int(np.searchsorted(t[:n], t[0] + REST_WINDOW * (t[n - 1] - t[0]), side="right"))
    cand = np.arange(max(1, last))
    total = np.zeros(len(cand))
    per_plane = []
    for frames, (x, y, w, h) in zip(planes, rois, strict=True):
        if x < 0 or y < 0 or w < 8 or h < 8 or y + h > frames.shape[1] or x + w > frames.shape[2]:
            return RestFrame(0, 0.0, [0.0] * len(planes), [0.0] * len(planes))  # the build names the bad ROI
        p = frames[:n, y : y + h, x : x + w].reshape(n, -1).astype(np.float32)
        p -= p.mean(axis=1, keepdims=True)
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        p /= np.where(norm > 0, norm, 1.0)
        r = (p @ p[cand].T >= REST_MATCH).mean(axis=0)  # per candidate: the fraction of frames it recurs in
        per_plane.append(r)
        total += r
    k = int(cand[np.flatnonzero(total >= total.max() - 1e-9)[0]])
    return RestFrame(
        k,
        float(t[k] - t[0]),
        [round(float(r[k]), 3) for r in per_plane],
        [round(float(r[0]), 3) for r in per_plane],
    )


def _t_org(frames: list[np.ndarray], roi: tuple[int, int, int, int]) -> np.ndarray:
    if not frames:
        raise TemplateError("no frames: a template needs at least the operator's frame")
    x, y, w, h = roi
    img0 = frames[0]
    if x < 0 or y < 0 or w < 8 or h < 8 or x + w > img0.shape[1] or y + h > img0.shape[0]:
        raise TemplateError(
            f"ROI {roi} is not inside the {img0.shape[1]}x{img0.shape[0]} first frame (or is under 8x8)"
        )
    t_org = np.ascontiguousarray(img0[y : y + h, x : x + w], dtype=np.uint8)
    if float(t_org.std()) < 1.0:
        raise TemplateError(f"ROI {roi} is (nearly) constant in the first frame: nothing to track")
    return t_org


def build(
    frames: list[np.ndarray], t: np.ndarray, roi: tuple[int, int, int, int], p: BuildParams = BuildParams()
) -> BuiltTemplate:
    """Build a template from pre-operative frames (grey uint8) with capture times t (s)."""
    if p.method not in ("robust", "plain"):
        raise TemplateError(f"unknown method {p.method!r} (robust or plain)")
    roi = tuple(int(v) for v in roi)  # type: ignore[assignment]
    t_org = _t_org(frames, roi)
    x, y, w, h = roi
    t = np.asarray(t, dtype=float)
    if len(t) != len(frames):
        raise TemplateError(f"{len(frames)} frames but {len(t)} capture times")
    if p.method == "plain":  # the paper's conventional template: nothing to check, nothing to refuse
        d: dict[str, Any] = {
            "method": "plain",
            "frames": len(frames),
            "checks_skipped": ["all: the plain template is T_org"],
        }
        empty = np.zeros((0, 2))
        return BuiltTemplate(
            t_org, np.ones((h, w), np.uint8), roi, "plain", t[:0], empty, empty, {**asdict(p), "diagnostics": d}
        )
    if len(frames) < p.min_frames:
        raise TemplateError(f"{len(frames)} frames: the robust template needs at least {p.min_frames}")
    fs = 1.0 / float(np.median(np.diff(t)))
    duration = float(t[-1] - t[0])
    d = {"method": "robust", "frames": len(frames), "fps": fs, "duration_s": duration}
    warnings: list[str] = []
    skipped: list[str] = []
    raw, xy, good = _trajectory(frames, t_org, roi, p, None, warnings)
    ml, b = _ml(xy, fs, duration, p, warnings, skipped)
    part = np.ones((h, w), bool)
    internal, from_centre = tj.block_motion(frames, ml, good, w, h, p.shadow_ratio)
    d["internal_motion_px"] = internal
    if not b.found:  # "over a breath" needs breaths: on a sweep or a ramp the measure only warns
        skipped.append("shear refusal (parts moving apart over a breath): no breathing period")
    if internal > p.max_internal_px:
        part = tj.centre_part(w, h, from_centre, p.max_internal_px)
        tiny = part.sum() < max(16, 0.1 * w * h)  # too small to build on
        if (part.all() and internal <= 2 * p.max_internal_px) or (not b.found and (part.all() or tiny)):
            part = np.ones((h, w), bool)  # no part, or too small a part, moves with the centre: keep it whole
        elif b.found and (part.all() or part.mean() < p.min_part):
            raise TemplateError(
                f"ROI {roi} straddles tissues that move differently: its parts move {internal:.1f} px apart "
                f"over a breath, and the part that moves with its centre is only {part.mean() * 100:.0f} % "
                "of it (a sliding interface, not a target): draw the ROI on one tissue"
            )
        over = "a breath" if b.found else "the recording"
        warnings.append(
            f"ROI {roi} straddles tissues that move differently (shear): its parts move {internal:.1f} px "
            f"apart over {over} (limit {p.max_internal_px:g} px); built on the part holding the ROI's "
            f"centre ({int(part.sum())} of {w * h} pixels)"
        )
        if not part.all():  # step 1 again on that part alone: the whole followed the other tissue
            raw, xy, good = _trajectory(frames, t_org, roi, p, part.astype(np.uint8), [])
            ml, b = _ml(xy, fs, duration, p, [], [])
    d["shear_masked_pixels"] = int((~part).sum())
    d["period"] = {"found": b.found, "hz": _finite(b.hz), "periods": b.periods, "why_not": b.why_not}
    d["power_above_1hz"] = _finite(b.power_above_1hz)
    d["outlier_frames"] = int((~good).sum())
    d["edge_frames"] = int((raw[:, 2] == 0.0).sum())
    mask, shadow_mask, m = _masks(frames, ml, good, t_org, part, p)
    d.update(m)
    well = good & (raw[:, 2] >= p.bank_min_score)  # bank entries only where T_org matched well
    bank, bank_masks = phase_bank(frames, ml, well, t_org, mask, shadow_mask & part, p)
    bank, bank_masks, ref = _consistent(frames[0], roi, bank, bank_masks, p.max_reference_px)
    offsets = entry_offsets(frames[0], roi, bank, bank_masks, p.max_reference_px, warnings)
    d["reference"] = ref
    d["entry_offsets_px"] = np.round(offsets, 3).tolist()
    d["bank_entries"] = len(bank)
    dropped = [r for r in ref if not r["kept"]]
    if dropped:
        warnings.append(
            f"{len(dropped)} bank entr{'y' if len(dropped) == 1 else 'ies'} dropped: not registering to T_org "
            f"at the operator's frame within {p.max_reference_px:g} px"
        )
    d["warnings"], d["checks_skipped"] = warnings, skipped
    params = {
        **asdict(p),
        "fps": fs,
        "breathing_hz": b.hz,  # NaN when no period was found (the diagnostics say null and why)
        "power_above_1hz": b.power_above_1hz,
        "duration_s": duration,
        "outlier_frames": d["outlier_frames"],
        "internal_motion_px": internal,
        "v_th": m["v_th"],
        "shadow_pixels": m["shadow_pixels"],
        "kept_fraction": m["kept_fraction"],
        "bank_size": len(bank),
        "diagnostics": d,
    }
    return BuiltTemplate(t_org, mask, roi, "robust", t - t[0], xy, ml, params, bank, bank_masks, offsets)


def _trajectory(
    frames, t_org, roi, p: BuildParams, mask, warnings: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 1's raw rows, the cleaned positions and the good frames; refuses a target that
    leaves the image in most frames, or that T_org matches in under ``min_matched_fraction``
    of them, and warns when it matches under half."""
    raw = tj.track_org(frames, t_org, roi[:2], p.search_radius_px, mask)
    edge = float(np.mean(raw[:, 2] == 0.0))
    if edge > p.max_edge_fraction:
        raise TemplateError(
            f"the target leaves the image in {edge * 100:.0f} % of the pre-operative frames "
            f"(limit {p.max_edge_fraction * 100:.0f} %): move the probe or the ROI"
        )
    cleaned = tj.clean_trajectory(raw, min_fraction=p.min_matched_fraction)
    lost = int((raw[:, 2] < 0.35).sum())
    if cleaned is None:
        raise TemplateError(
            f"the original template is lost in {lost} of {len(raw)} pre-operative frames (it must match in "
            f"{p.min_matched_fraction * 100:.0f} %): choose a more distinctive ROI"
        )
    if lost > len(raw) / 2:
        warnings.append(
            f"the original template is lost in {lost} of {len(raw)} pre-operative frames (out of the plane, "
            f"shadowed or decorrelated there): built on the {len(raw) - lost} it matches"
        )
    return raw, *cleaned


def _ml(
    xy, fs: float, duration: float, p: BuildParams, warnings: list, skipped: list
) -> tuple[np.ndarray, tj.Breathing]:
    """The maximum-likelihood trajectory, and the breathing checks that could be made."""
    b = tj.breathing(xy, fs, duration, p.min_periods)
    cutoff = p.cutoff_hz
    if not b.found:
        skipped.append(
            f"breathing period ({b.why_not}): the trajectory is used as measured, low-passed at {cutoff:g} Hz"
        )
        skipped.append("cut-off against the breathing frequency")
    elif cutoff < 3 * b.hz:
        cutoff = 3 * b.hz
        warnings.append(f"cut-off raised from {p.cutoff_hz:g} to {cutoff:.2f} Hz: breathing at {b.hz:.2f} Hz")
    return tj.lowpass(xy, cutoff, fs), b


def _finite(v: float) -> float | None:
    """JSON has no NaN: a value that could not be measured is null."""
    return float(v) if math.isfinite(v) else None


def _masks(frames, ml, good, t_org: np.ndarray, part: np.ndarray, p: BuildParams):
    """Steps 2 and 3 along the trajectory, within ``part``: (mask, shadow mask, diagnostics)."""
    h, w = t_org.shape
    shadow_count = np.zeros((h, w), np.float64)
    va = np.zeros((h, w), np.float64)
    used = 0
    tf = t_org.astype(np.float32)
    for img, (mx, my), ok in zip(frames, ml, good, strict=True):
        cut = tj.patch(img, mx, my, w, h) if ok else None
        if cut is None:
            continue
        shadow = cv2.blur(img, (7, 7)).astype(np.float32) < p.shadow_ratio * float(np.median(img))
        sp = tj.patch(shadow.astype(np.float32), mx, my, w, h)
        if sp is None:  # same shape and position as ``cut``, which was inside the frame
            raise RuntimeError(f"shadow patch at ({mx}, {my}) outside a frame its image patch is inside")
        shadow_count += sp > 0.5
        va += np.abs(cut - tf)
        used += 1
    if used < p.min_frames:
        raise TemplateError(f"the trajectory is inside the frame in only {used} frames: too few to build on")
    shadow_mask = (shadow_count / used) > p.shadow_fraction
    va /= used
    keep = ~shadow_mask & part
    vals = va[keep] if keep.any() else va.ravel()
    med = float(np.median(vals))
    mad = float(np.median(np.abs(vals - med))) * 1.4826
    v_th = med + p.mad_k * mad
    floor_th = float(np.quantile(vals, 1 - p.min_keep * keep.mean())) if keep.any() else v_th
    v_th = max(v_th, floor_th, energy_floor(va, t_org, keep, p.min_energy))
    texture = keep & (va > v_th)
    keep &= va <= v_th
    if keep.sum() < max(16, 0.1 * w * h) or float(t_org[keep].std()) < 1.0:
        raise TemplateError(f"the robust template keeps only {int(keep.sum())} of {w * h} pixels with texture")
    diag = {
        "shadow_pixels": int((shadow_mask & part).sum()),
        "texture_pixels": int(texture.sum()),
        "v_th": v_th,
        "kept_fraction": float(keep.mean()),
        "frames_used": used,
    }
    return keep.astype(np.uint8), shadow_mask, diag


def energy_floor(va: np.ndarray, tpl: np.ndarray, keep: np.ndarray, min_energy: float) -> float:
    """The lowest v_th at which the pixels of ``keep`` with v_a <= v_th hold ``min_energy`` of
    the template's contrast energy (sum of squared deviations from its mean) within ``keep``.

    Step 3's outlier rule alone removes what changes most, and on a target in a flat background
    (a wire echo in water, a stone in fluid) that is the target itself: the mask would keep
    featureless background, which matches anywhere."""
    if not keep.any():
        return 0.0
    t = tpl.astype(np.float64)[keep]
    e = (t - t.mean()) ** 2
    v = va[keep]
    order = np.argsort(v)
    cum = np.cumsum(e[order])
    if cum[-1] <= 0:
        return 0.0
    i = int(np.searchsorted(cum, min_energy * cum[-1]))
    return float(v[order[min(i, len(v) - 1)]])


def register_offset(frame: np.ndarray, x: int, y: int, image: np.ndarray, mask: np.ndarray | None, r: int = 4):
    """(offset px, score) of the best match of (image, mask) within +-r px of (x, y) in frame."""
    box = search_box(x, y, r, frame.shape, image.shape)
    if box is None:
        return float("inf"), -1.0
    x0, y0, x1, y1 = box
    h, w = image.shape
    region = frame[y0 : y1 + h, x0 : x1 + w]
    try:
        px, py, s = peak(PreparedTemplate(image, mask, region.shape).scores(region))
    except ValueError:  # constant under its mask
        return float("inf"), -1.0
    return float(math.hypot(x0 + px - x, y0 + py - y)), s


def entry_offsets(frame0, roi, bank, bank_masks, max_px: float, warnings: list[str] | None = None) -> np.ndarray:
    """(K, 2) px: where each entry registers in the operator's frame, from the ROI's corner,
    to the continuous correlation maximum (:func:`ncc.refine`), each axis within +-max_px.

    An entry is cut where step 1's trajectory put the target at its phase, and that
    trajectory is off by a fraction of a pixel, differently per phase: when the entry wins a
    frame it carries its offset into the position. T_org's own (entry 0, masked) is zero to
    the refinement's precision; the others' are what the tracker takes off their matches. Where
    the refinement cannot be made (the ROI at the frame's edge, a failed iteration) it is 0."""
    x, y = roi[:2]
    out = np.zeros((len(bank), 2))
    for k in range(len(bank)):
        fine = refine(frame0, bank[k], bank_masks[k], float(x), float(y))
        if fine is not None:
            off = np.array((fine[0] - x, fine[1] - y))
            out[k] = np.clip(off, -max_px, max_px)
            if warnings is not None and np.abs(off).max() > max_px:
                warnings.append(
                    f"bank entry {k} registers {np.round(off, 2).tolist()} px from T_org at the operator's frame: "
                    f"its offset is clipped to +-{max_px:g} px (its matches keep the rest as a bias)"
                )
        elif warnings is not None:
            warnings.append(f"bank entry {k}'s offset could not be measured at the operator's frame: none taken off")
    return out


def _consistent(frame0, roi, bank, bank_masks, max_px: float):
    """Keep the entries that register to T_org at the operator's frame within max_px (entry 0,
    T_org with its mask, always does unless the mask left it ambiguous)."""
    x, y = roi[:2]
    report, keep = [], []
    for k in range(len(bank)):
        off, s = register_offset(frame0, x, y, bank[k], bank_masks[k])
        ok = off <= max_px
        report.append({"entry": k, "offset_px": _finite(off), "score": s, "kept": bool(ok)})
        keep.append(ok)
    if not keep[0]:
        raise TemplateError(
            f"the masked template does not register to T_org at the operator's frame "
            f"({report[0]['offset_px']} px off): the mask left nothing distinctive; choose another ROI"
        )
    idx = np.nonzero(keep)[0]
    return bank[idx], bank_masks[idx], report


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
        patches = [q for q in (tj.patch(frames[i], ml[i][0], ml[i][1], w, h) for i in sel) if q is not None]
        if len(patches) < 3:
            continue
        stack = np.stack(patches)
        med = np.median(stack, axis=0)
        rep = stack[int(np.argmin(np.abs(stack - med).mean(axis=(1, 2))))]  # the most typical frame
        va = np.abs(stack - rep).mean(axis=0)
        keep = ~shadow_mask
        vals = va[keep] if keep.any() else va.ravel()
        m0 = float(np.median(vals))
        th = max(
            m0 + p.mad_k * 1.4826 * float(np.median(np.abs(vals - m0))),
            float(np.quantile(vals, 1 - p.min_keep)),
            energy_floor(va, rep, keep, p.min_energy),
        )
        keep &= va <= th
        if keep.sum() < max(16, 0.1 * w * h) or float(rep[keep].std()) < 1.0:
            continue
        images.append(np.clip(rep, 0, 255).astype(np.uint8))
        masks.append(keep.astype(np.uint8))
    return np.stack(images), np.stack(masks)


def save(tpl: BuiltTemplate, path: str | Path) -> None:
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
        bank_offsets=tpl.bank_offsets if tpl.bank_offsets is not None else np.zeros((0, 2)),
    )


def _roi(v: np.ndarray) -> tuple[int, int, int, int]:
    """A stored roi as (x, y, w, h); a wrong length is a ValueError."""
    x, y, w, h = (int(q) for q in v)
    return x, y, w, h


def load(path: str | Path) -> BuiltTemplate:
    """Read a template file; a wrong or missing field is a TemplateError naming the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise TemplateError(f"{path}: template format {version}, this program reads {FORMAT_VERSION}")
            tpl = BuiltTemplate(
                z["image"].astype(np.uint8),
                z["mask"].astype(np.uint8),
                _roi(z["roi"]),
                str(z["method"]),
                z["t"],
                z["raw_xy"],
                z["ml_xy"],
                json.loads(str(z["params"])),
                z["bank"].astype(np.uint8),
                z["bank_masks"].astype(np.uint8),
                z["bank_offsets"].astype(float) if "bank_offsets" in z.files else None,  # absent before 2026-12
            )
    except TemplateError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise TemplateError(f"{path}: not a template file ({exc})") from None
    if tpl.image.shape != tpl.mask.shape:
        raise TemplateError(f"{path}: mask shape {tpl.mask.shape} != template {tpl.image.shape}")
    o = tpl.bank_offsets
    if o is not None and len(o) and tpl.bank is not None:  # every tracked position is shifted by one of them
        limit = float(tpl.params.get("max_reference_px", BuildParams.max_reference_px))
        if o.shape != (len(tpl.bank), 2) or not np.all(np.isfinite(o)) or np.abs(o).max() > limit + 1e-9:
            raise TemplateError(
                f"{path}: bank_offsets must be {len(tpl.bank)} finite (dx, dy) pairs within +-{limit:g} px, "
                f"one per bank entry (got shape {o.shape}, values {np.round(o.ravel()[:4], 3).tolist()}...)"
            )
    return tpl
