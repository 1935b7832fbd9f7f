"""Wire echoes in an N-wire image: candidate dots, the N's three collinear dots per layer, labelled.

The method follows PLUS's fCal segmentation (``vtkPlusFidSegmentation``, ``...FidLineFinder``,
``...FidLabeling``); the code is ours.

1. **Candidate dots.** A wire cut across is a small compact echo; the phantom's walls, the water
   surface and reverberations are long. A morphological top-hat with a bar in each of four
   directions (0, 45, 90, 135 deg; bar half-length ``MorphologicalOpeningBarSizeMm``) removes
   whatever is long in any direction, an opening with a disc (``MorphologicalOpeningCircleRadiusMm``)
   removes speckle smaller than a wire's echo, pixels under ``ThresholdImagePercent`` of the
   range are dropped, and every 8-connected cluster in the clip rectangle becomes a dot at its
   intensity-weighted centroid, scored by its summed intensity. The strongest
   ``NumberOfMaximumFiducialPointCandidates`` are kept.
2. **Lines.** Every three candidates within ``CollinearPointsMaxDistanceFromLineMm`` of one line,
   at an angle within [``MinThetaDegrees``, ``MaxThetaDegrees``] of the image's x axis, whose outer
   distance fits one N (its side-wire distance, up to an oblique cut of ``MAX_CUT_ANGLE_DEG``,
   +- ``MaxLinePairDistanceErrorPercent``), and whose middle dot falls where that N's diagonal can be.
3. **Pattern.** One line per N, no dot shared, parallel within ``MaxAngleDifferenceDegrees``,
   consecutive lines as far apart as the N planes are (same tolerance rule), the strongest such
   set wins (summed dot intensity). A frame without a complete set is not segmented.

Labelling: lines run top to bottom in the image in the phantom definition's order (or bottom to
top), and within each line wire 1 is on the right (or the left) of the MF image. Which of these
holds is a property of how the phantom was scanned, the same for a whole recording; the probe
calibration decides it from the data (see :mod:`niuts_daemon.calibration.probe`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from niuts_daemon.calibration.phantom import Phantom, SegmentationParams

# A freehand sweep tilts the image plane against the N; past this the middle point is poorly
# determined anyway, so longer cuts are not accepted as lines.
MAX_CUT_ANGLE_DEG = 35.0
# PLUS keeps dots this far inside the clip rectangle (its MIN_WINDOW_DIST)
EDGE_MARGIN_PX = 8


@dataclass(frozen=True)
class Dot:
    """A candidate wire echo: position (px, MF image) and summed intensity (sum of pixel/255)."""

    x: float
    y: float
    intensity: float


@dataclass(frozen=True)
class Line:
    """Three collinear candidate dots (indices into the frame's dot list), ordered along x."""

    dots: tuple[int, int, int]
    theta_deg: float
    length_px: float
    nwire: int  # the N whose length it fits
    score: float


def _line_kernel(half: int, angle: int) -> np.ndarray:
    n = 2 * half + 1
    k = np.zeros((n, n), np.uint8)
    for i in range(n):
        if angle == 0:
            k[half, i] = 1
        elif angle == 90:
            k[i, half] = 1
        elif angle == 45:
            k[n - 1 - i, i] = 1
        else:
            k[i, i] = 1
    return k


def _disc_kernel(r: int) -> np.ndarray:
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return (np.hypot(xx, yy) <= r).astype(np.uint8)


def candidate_dots(image: np.ndarray, p: SegmentationParams) -> list[Dot]:
    """The candidate wire echoes of one MF image (uint8, H x W), strongest first."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a 2-D uint8 image, got {image.dtype} {image.shape}")
    h, w = image.shape
    bar = int(math.floor(p.opening_bar_size_mm / p.approximate_spacing_mm + 0.5))
    rad = int(math.floor(p.opening_circle_radius_mm / p.approximate_spacing_mm + 0.5))
    x0 = max(p.clip_origin[0], bar + 1)
    y0 = max(p.clip_origin[1], bar + 1)
    x1 = min(p.clip_origin[0] + p.clip_size[0], w - bar - 1)
    y1 = min(p.clip_origin[1] + p.clip_size[1], h - bar - 1)
    if x1 <= x0 or y1 <= y0:
        return []
    work = image.copy()
    for angle in (0, 45, 90, 135):
        opened = cv2.morphologyEx(work, cv2.MORPH_OPEN, _line_kernel(bar, angle), borderValue=0)
        work = cv2.subtract(work, opened)
    if rad > 0:
        work = cv2.morphologyEx(work, cv2.MORPH_OPEN, _disc_kernel(rad), borderValue=0)
    roi = np.zeros_like(work)
    roi[y0:y1, x0:x1] = work[y0:y1, x0:x1]
    lo, hi = int(roi.min()), int(roi.max())
    thresh = lo + int(math.floor((hi - lo) * p.threshold_image_percent / 100.0 + 0.5))
    if hi == 0:
        return []
    roi[roi < thresh] = 0
    n, labels = cv2.connectedComponents((roi > 0).astype(np.uint8), connectivity=8)
    if n <= 1:
        return []
    lab = labels.ravel()
    val = roi.ravel().astype(float) / 255.0
    yy, xx = np.divmod(np.arange(lab.size), w)
    tot = np.bincount(lab, val, n)
    cx = np.bincount(lab, val * xx, n)
    cy = np.bincount(lab, val * yy, n)
    dots = []
    for i in range(1, n):
        if tot[i] <= 0:
            continue
        x, y = cx[i] / tot[i], cy[i] / tot[i]
        if x0 + EDGE_MARGIN_PX <= x < x1 - EDGE_MARGIN_PX and y0 + EDGE_MARGIN_PX <= y < y1 - EDGE_MARGIN_PX:
            dots.append(Dot(float(x), float(y), float(tot[i])))
    dots.sort(key=lambda d: -d.intensity)
    return dots[: p.max_candidates]


def _window(expected: float, tol: float) -> tuple[float, float]:
    return expected * (1.0 - tol), expected * (1.0 + tol) / math.cos(math.radians(MAX_CUT_ANGLE_DEG))


def find_lines(dots: list[Dot], phantom: Phantom) -> list[Line]:
    """Every triple of dots that can be one N's cut (see the module docstring, step 2)."""
    p = phantom.segmentation
    sp = p.approximate_spacing_mm
    tol = p.max_line_pair_distance_error_percent / 100.0
    max_off = p.collinear_max_distance_mm / sp
    windows = [_window(nw.side_distance_mm / sp, tol) for nw in phantom.nwires]
    alphas = [nw.alpha_range() for nw in phantom.nwires]
    xy = np.array([[d.x, d.y] for d in dots]) if dots else np.zeros((0, 2))
    out: list[Line] = []
    for tri in itertools.combinations(range(len(dots)), 3):
        pts = xy[list(tri)]
        order = np.argsort(pts[:, 0])
        a, m, b = pts[order]
        ab = b - a
        length = float(np.hypot(*ab))
        if length <= 0:
            continue
        u = ab / length
        off = abs(float(u[0] * (m - a)[1] - u[1] * (m - a)[0]))
        if off > max_off:
            continue
        theta = math.degrees(math.atan2(ab[1], ab[0]))
        if not (p.min_theta_deg <= theta <= p.max_theta_deg):
            continue
        t = float((m - a) @ u) / length
        idx = tuple(int(tri[i]) for i in order)
        for k, (lo, hi) in enumerate(windows):
            if not lo <= length <= hi:
                continue
            # alpha from either end: the labelling (which side is wire 1) is decided later
            a0, a1 = alphas[k]
            margin = tol * (a1 - a0) + 0.02
            if not any(a0 - margin <= q <= a1 + margin for q in (t, 1.0 - t)):
                continue
            score = sum(dots[i].intensity for i in idx)
            out.append(Line((idx[0], idx[1], idx[2]), theta, length, k, score))
    return out


def _distance_between(la: Line, lb: Line, xy: np.ndarray) -> float:
    a, b = xy[la.dots[0]], xy[la.dots[2]]
    u = (b - a) / np.linalg.norm(b - a)
    c = xy[list(lb.dots)].mean(axis=0) - a
    return abs(float(u[0] * c[1] - u[1] * c[0]))


def find_pattern(dots: list[Dot], phantom: Phantom, top_first: bool = True) -> list[Line] | None:
    """The best set of one line per N (definition order top to bottom, or bottom to top), or None."""
    p = phantom.segmentation
    sp = p.approximate_spacing_mm
    tol = p.max_line_pair_distance_error_percent / 100.0
    k_n = len(phantom.nwires)
    lines = find_lines(dots, phantom)
    if not dots:
        return None
    xy = np.array([[d.x, d.y] for d in dots])
    by_n: list[list[Line]] = [[ln for ln in lines if ln.nwire == k] for k in range(k_n)]
    if any(not b for b in by_n):
        return None
    gaps = [_window(g / sp, tol) for g in phantom.pattern_spacing_mm()]

    def mean_y(ln: Line) -> float:
        return float(xy[list(ln.dots), 1].mean())

    best: list[Line] | None = None
    best_score = -1.0
    for combo in itertools.product(*by_n):
        used = [i for ln in combo for i in ln.dots]
        if len(set(used)) != len(used):
            continue
        ys = [mean_y(ln) for ln in combo]
        if any((ys[k + 1] <= ys[k]) if top_first else (ys[k + 1] >= ys[k]) for k in range(k_n - 1)):
            continue
        thetas = [ln.theta_deg for ln in combo]
        if max(thetas) - min(thetas) > p.max_angle_difference_deg:
            continue
        ok = True
        for k in range(k_n - 1):
            lo, hi = gaps[k]
            if not lo <= _distance_between(combo[k], combo[k + 1], xy) <= hi:
                ok = False
                break
        if not ok:
            continue
        score = sum(ln.score for ln in combo)
        if score > best_score:
            best, best_score = list(combo), score
    return best


def segment_frame(
    image: np.ndarray, phantom: Phantom, orders: tuple[bool, ...] = (True,)
) -> dict[bool, np.ndarray | None]:
    """The N pattern's dots of one frame for each line order asked (``True``: the definition's first N on top).

    Each result is a (n_nwires, 3, 2) array (px) in the definition's order of N, the dots of each
    line in increasing x (which end is wire 1 is the caller's labelling), or None where no
    complete pattern was found. The candidate dots are found once for all orders.
    """
    dots = candidate_dots(image, phantom.segmentation)
    out: dict[bool, np.ndarray | None] = {}
    for top_first in orders:
        pattern = find_pattern(dots, phantom, top_first)
        out[top_first] = (
            None if pattern is None else np.array([[[dots[i].x, dots[i].y] for i in ln.dots] for ln in pattern])
        )
    return out
