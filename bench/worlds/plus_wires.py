"""Real wire-phantom recordings from PLUS (shared/data/plus), scored against what is known of them.

* ``USTC_FrameGrabber_TemplateTranslationData``: an N-wire phantom moved by a stepper; the truth
  is the encoder (``TemplatePosition``, mm). Each wire echo is tracked with ROIs of several sizes,
  its displacement is fitted against the encoder (a linear map per image axis: the echo moves by
  the stepper axis' tilt, or along a diagonal wire) and the residual is the tracking error.
  A brightness-centroid tracker of the same echo, fitted the same way, is the reference: the
  residual no tracker can go below on these frames (the echo's own wobble, the encoder's error).
* ``fCal_Test_{Calibration,Validation}_3NWires``: freehand sweeps over the fCal 3 N-wire
  phantom; the truth is PLUS's own segmentation of every wire dot in every frame
  (``FreehandCalibration3NWires.results.xml``, matched to the frames by timestamp).

In both, each recording is the pre-operative one (the template is built on it, the operator's
frame is its first) and the live one, and tracking starts at the operator's ROI.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np

from drivers.imaging.plus import read_sequence
from niuts_daemon.tracking import template as tm
from niuts_daemon.tracking.offline import tracker_for

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "plus" / "TestImages"
USTC = DATA / "USTC_FrameGrabber_TemplateTranslationData.igs.mha"
USTC_SPACING = (0.266593, 0.263840)  # USTC_FrameGrabber_StepperCalibrationResultBaseline.xml
FCAL = {
    "fcal_calibration": DATA / "fCal_Test_Calibration_3NWires.igs.mha",
    "fcal_validation": DATA / "fCal_Test_Validation_3NWires.igs.mha",
}
FCAL_RESULTS = DATA / "FreehandCalibration3NWires.results.xml"
SIZES = (24, 32, 40)


def track(frames: list[np.ndarray], ts: np.ndarray, roi) -> tuple[np.ndarray, dict | None, str | None]:
    """(N, 2) top-left positions, NaN where not trusted, the build's diagnostics, the refusal."""
    try:
        t = tm.build(frames, ts, roi)
    except tm.TemplateError as exc:
        return np.full((len(frames), 2), np.nan), None, str(exc)
    tr = tracker_for(t)
    tr.start_at(float(roi[0]), float(roi[1]), float(ts[0]))  # the operator's frame: at the ROI
    out = [(float(roi[0]), float(roi[1]))]
    for img, tt in zip(frames[1:], ts[1:], strict=True):
        o = tr.step(img, float(tt))
        out.append(o.pos if o.pos is not None else (np.nan, np.nan))
    return np.asarray(out), t.diagnostics, None


def centroid_track(frames: list[np.ndarray], c0: tuple[float, float], half: int) -> np.ndarray:
    """The reference: the brightness centroid (above half the local peak) in a window that follows it."""
    c = np.asarray(c0, float)
    out = []
    for img in frames:
        for _ in range(2):
            x0, y0 = int(round(c[0])) - half, int(round(c[1])) - half
            win = cv2.GaussianBlur(img, (3, 3), 0)[max(0, y0) : y0 + 2 * half + 1, max(0, x0) : x0 + 2 * half + 1]
            win = win.astype(float)
            thr = np.median(win) + 0.5 * (win.max() - np.median(win))
            wgt = np.clip(win - thr, 0, None)
            yy, xx = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
            c = np.array([max(0, x0) + (wgt * xx).sum() / wgt.sum(), max(0, y0) + (wgt * yy).sum() / wgt.sum()])
        out.append(c.copy())
    return np.asarray(out)


def _fit_residual(xy: np.ndarray, enc: np.ndarray, spacing) -> tuple[float, float]:
    """RMS and max (mm) of the displacement's residual from a linear map of the encoder."""
    mm = (xy - xy[0]) * np.asarray(spacing)
    a = np.column_stack([enc - enc[0], np.ones_like(enc)])
    coef, *_ = np.linalg.lstsq(a, mm, rcond=None)
    r = np.hypot(*(mm - a @ coef).T)
    return float(np.sqrt((r**2).mean())), float(r.max())


def ustc() -> dict:
    """Every wire echo of the stepper recording, at every ROI size, against the encoder."""
    seq = read_sequence(USTC)
    frames, ts = list(seq.frames), seq.timestamps - seq.timestamps[0]
    enc = seq.values("TemplatePosition")
    f0 = frames[0]
    _, bw = cv2.threshold(cv2.GaussianBlur(f0, (5, 5), 0), float(np.percentile(f0, 99.7)), 255, cv2.THRESH_BINARY)
    n, _, stats, cents = cv2.connectedComponentsWithStats(bw.astype(np.uint8))
    echoes = []
    for c in np.argsort(-stats[1:, cv2.CC_STAT_AREA])[:8] + 1:
        cx, cy = cents[c]
        ref = centroid_track(frames, (cx, cy), 8)
        if np.ptp(ref, axis=0).max() < 0.5:
            continue  # does not move at all: a screen marker, not a wire echo
        echoes.append((cx, cy, ref))
    rois = []
    for cx, cy, ref in echoes:
        ref_rms, ref_max = _fit_residual(ref, enc, USTC_SPACING)
        for w in SIZES:
            roi = (int(round(cx - (w - 1) / 2)), int(round(cy - (w - 1) / 2)), w, w)
            if roi[0] < 0 or roi[1] < 0 or roi[0] + w > f0.shape[1] or roi[1] + w > f0.shape[0]:
                continue
            xy, diag, why = track(frames, ts, roi)
            ok = np.all(np.isfinite(xy), axis=1)
            row = {"roi": list(roi), "echo_px": [float(cx), float(cy)], "built": why is None, "refusal": why}
            row["coverage"] = float(ok.mean())
            row["centroid_residual_rms_mm"], row["centroid_residual_max_mm"] = ref_rms, ref_max
            if ok.all():
                row["residual_rms_mm"], row["residual_max_mm"] = _fit_residual(xy, enc, USTC_SPACING)
            if diag:
                row["warnings"] = diag.get("warnings", [])
                row["period_found"] = diag.get("period", {}).get("found")
            rois.append(row)
    return {"file": USTC.name, "encoder_range_mm": float(np.ptp(enc)), "rois": rois, **_summary(rois)}


def _fcal_truth(seq) -> dict[str, np.ndarray]:
    """Per wire, PLUS's segmented position in each frame of seq (NaN where PLUS has none)."""
    root = ET.parse(FCAL_RESULTS).getroot()
    by_t: dict[float, dict[str, tuple[float, float]]] = {}
    for fr in root.iter("Frame"):
        tf = fr.find("TrackedFrame")
        pts = fr.find("SegmentedPoints")
        if tf is None or pts is None or fr.get("SegmentationStatus") != "OK":
            continue
        by_t[round(float(tf.get("Timestamp")), 2)] = {
            p.get("WireName"): tuple(float(v) for v in p.get("Position").split()[:2]) for p in pts
        }
    names = sorted({n for d in by_t.values() for n in d})
    truth = {n: np.full((len(seq), 2), np.nan) for n in names}
    for i, t in enumerate(seq.timestamps):
        d = by_t.get(round(float(t), 2))
        for n, p in (d or {}).items():
            truth[n][i] = p
    return truth


def fcal(name: str) -> dict:
    """Every wire dot of a freehand fCal sweep, at every ROI size, against PLUS's segmentation."""
    seq = read_sequence(FCAL[name])
    frames, ts = list(seq.frames), seq.timestamps - seq.timestamps[0]
    truth = _fcal_truth(seq)
    spacing = 0.076  # mm/px: the column norms of PLUS's ImageToProbe (0.078, 0.074)
    rois = []
    for wire, tr in truth.items():
        if not np.all(np.isfinite(tr[0])):
            continue
        for w in SIZES:
            roi = (int(round(tr[0, 0] - (w - 1) / 2)), int(round(tr[0, 1] - (w - 1) / 2)), w, w)
            xy, diag, why = track(frames, ts, roi)
            c = xy + (w - 1) / 2
            # the operator's ROI is placed to the pixel: errors are of the displacement from frame 0
            d = np.hypot(*((c - c[0]) - (tr - tr[0])).T) * spacing
            known = np.all(np.isfinite(tr), axis=1)
            e = np.where(np.isfinite(d), d, np.inf)[known]
            fin = e[np.isfinite(e)]
            rois.append(
                {
                    "roi": list(roi),
                    "wire": wire,
                    "built": why is None,
                    "refusal": why,
                    "coverage": float(np.isfinite(e).mean()),
                    "miss_rate_pct": float(100 * np.mean(e > 1.5)),
                    "mean_mm": float(fin.mean()) if fin.size else None,
                    "largest_trusted_error_mm": float(fin.max()) if fin.size else None,
                    "warnings": (diag or {}).get("warnings", []),
                }
            )
    return {
        "file": FCAL[name].name,
        "truth": FCAL_RESULTS.name + " (PLUS's segmentation)",
        "rois": rois,
        **_summary(rois),
    }


def _summary(rois: list[dict]) -> dict:
    built = [r for r in rois if r["built"]]
    out = {
        "rois_drawn": len(rois),
        "refused": len(rois) - len(built),
        "min_coverage": min((r["coverage"] for r in rois), default=None),
    }
    if rois and "residual_rms_mm" in rois[0] or any("residual_rms_mm" in r for r in rois):
        gaps = [r["residual_rms_mm"] - r["centroid_residual_rms_mm"] for r in rois if "residual_rms_mm" in r]
        out["worst_rms_over_centroid_mm"] = max(gaps) if gaps else None
        out["worst_residual_max_mm"] = max((r["residual_max_mm"] for r in rois if "residual_max_mm" in r), default=None)
    if any("largest_trusted_error_mm" in r for r in rois):
        errs = [r["largest_trusted_error_mm"] for r in rois if r.get("largest_trusted_error_mm") is not None]
        means = [r["mean_mm"] for r in rois if r.get("mean_mm") is not None]
        out["largest_trusted_error_mm"] = max(errs, default=None)
        out["mean_mm"] = float(np.mean(means)) if means else None
        out["worst_miss_rate_pct"] = max((r["miss_rate_pct"] for r in rois), default=None)
    return out


def evaluate_all() -> dict:
    """Every PLUS wire recording that is present."""
    out = {}
    if USTC.exists():
        out["plus_ustc_stepper"] = ustc()
    for name, path in FCAL.items():
        if path.exists() and FCAL_RESULTS.exists():
            out[name] = fcal(name)
    return out


def describe(name: str, r: dict) -> str:
    """One line per recording for the terminal."""
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    s = f"wires {name}: {r['rois_drawn']} ROIs, refused {r['refused']}, min coverage {f(r['min_coverage'])}"
    if "worst_rms_over_centroid_mm" in r:
        s += f", residual RMS worst +{f(r['worst_rms_over_centroid_mm'])} mm over the centroid's, max {f(r['worst_residual_max_mm'])} mm"
    if "largest_trusted_error_mm" in r:
        s += f", mean {f(r['mean_mm'])} mm, largest trusted error {f(r['largest_trusted_error_mm'])} mm, worst miss {f(r['worst_miss_rate_pct'])} %"
    return s
