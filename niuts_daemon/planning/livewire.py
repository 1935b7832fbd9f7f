"""Livewire segmentation of a lesion, slice by slice, from a few anchor points (Tang et al. 3.5).

Each slice (a plane of constant z in the volume, parallel to the treatment plane) is
segmented with OpenCV's ``segmentation.IntelligentScissorsMB`` (Mortensen and Barrett's
intelligent scissors, the Livewire of the paper): the optimal path between consecutive
anchors over a cost built from edges (zero crossings of the Laplacian), gradient magnitude and
direction, closed back to the first anchor. OpenCV's is maintained and fast (about 13 ms per
80x80 slice); writing our own Dijkstra over the same costs would add nothing.

Speckle makes the raw image's edges everywhere, so the slice is smoothed first (Gaussian,
``smooth_px``). Neighbouring slices are segmented by propagation: the last contour is
resampled to ``n_anchors`` points, each point is moved along the contour's normal (within
``snap_px``) to the strongest edge of the new slice with the seed's polarity (darker inside
for a hypoechoic lesion, brighter for a hyperechoic one), and Livewire joins them.
Propagation stops where the lesion ends: the contour shrinks below ``min_area_px`` or its
edge strength falls below ``stop_ratio`` of the seed slice's. It stops too at a slice where
OpenCV's search fails (:class:`LivewireError`); on an anchored slice that error names the anchors.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


class LivewireError(ValueError):
    """OpenCV's intelligent scissors failed between two anchors (named in the message)."""


@dataclass(frozen=True)
class LivewireParams:
    """Smoothing, edge costs, propagation and its stopping rule (pixels of the slice)."""

    smooth_px: float = 1.0
    gradient_limit: float = 60.0  # gradients above this cost the same (speckle edges are weaker)
    n_anchors: int = 8  # anchors per propagated slice
    snap_px: int = 3
    min_area_px: float = 12.0
    stop_ratio: float = 0.35
    # the propagated contours regularised across slices (see segmentation.smooth_across_slices):
    # Gaussian widths in slices and in rays (of ``n_rays`` about each contour's centre); 0 turns it off
    smooth_slices: float = 1.0
    smooth_rays: float = 2.0
    n_rays: int = 90


@dataclass(frozen=True)
class SliceContour:
    """A closed contour on slice ``index`` (pixel x, y of the slice), and where it came from."""

    index: int
    points_px: np.ndarray  # (M, 2) x then y: Livewire's pixels (int), sub-pixel once regularised
    anchors_px: np.ndarray  # (A, 2)
    source: str  # "anchors" or "propagated"

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) booleans inside the contour.

        The contour runs through the centres of edge pixels, and filling that polygon would
        count each of them whole: a ring half a pixel wide outside the line. So the polygon is
        drawn half a pixel inward (towards its centroid), with sub-pixel vertices.
        """
        pts = self.points_px.astype(float)
        d = pts - pts.mean(axis=0)
        q = pts - 0.5 * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        m = np.zeros(shape, np.uint8)
        cv2.fillPoly(m, [np.rint(q * 16).astype(np.int32).reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=4)
        return m.astype(bool)

    @property
    def area_px(self) -> float:
        """The polygon's area in pixels."""
        return float(abs(cv2.contourArea(self.points_px.astype(np.float32).reshape(-1, 1, 2))))


def _prepare(img: np.ndarray, p: LivewireParams) -> np.ndarray:
    if img.ndim != 2:
        raise ValueError(f"a slice must be 2-D, got shape {img.shape}")
    f = cv2.GaussianBlur(img.astype(np.float32), (0, 0), p.smooth_px) if p.smooth_px > 0 else img.astype(np.float32)
    return np.clip(f, 0, 255).astype(np.uint8)


def _clip_pt(pt, shape: tuple[int, int]) -> tuple[int, int]:
    h, w = shape
    return int(np.clip(round(float(pt[0])), 0, w - 1)), int(np.clip(round(float(pt[1])), 0, h - 1))


def livewire(img: np.ndarray, anchors_px, p: LivewireParams | None = None) -> np.ndarray:
    """The closed Livewire contour (M, 2) through ``anchors_px`` (x, y; at least 3) on a slice."""
    p = p or LivewireParams()
    anchors = np.asarray(anchors_px, dtype=float).reshape(-1, 2)
    if len(anchors) < 3:
        raise ValueError(f"Livewire needs at least 3 anchors for a closed contour, got {len(anchors)}")
    sm = _prepare(img, p)
    tool = cv2.segmentation.IntelligentScissorsMB()
    tool.setEdgeFeatureZeroCrossingParameters(gradient_magnitude_min_value=0.0)
    tool.setGradientMagnitudeMaxLimit(p.gradient_limit)
    tool.applyImage(sm)
    pts = [_clip_pt(a, sm.shape) for a in anchors]
    path: list[np.ndarray] = []
    for i, src in enumerate(pts):
        dst = pts[(i + 1) % len(pts)]
        try:
            tool.buildMap(src)
            seg = tool.getContour(dst, backward=True).reshape(-1, 2)  # from src to dst
        except cv2.error as exc:  # e.g. "Map is invalid. Contour loop is detected", seen once in the room
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise LivewireError(f"Livewire found no path from anchor {src} to anchor {dst}: {msg}") from None
        if len(seg) and tuple(seg[0]) != src:
            seg = seg[::-1]
        path.append(seg[:-1] if len(seg) > 1 else seg)
    return np.concatenate(path, axis=0).astype(np.int32)


def _resample(points: np.ndarray, n: int) -> np.ndarray:
    closed = np.vstack([points, points[:1]]).astype(float)
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    t = np.linspace(0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)


def _edge_strength(sm: np.ndarray, pts: np.ndarray, center: np.ndarray, r: float = 2.0) -> float:
    """Mean outward grey step across the contour (outside minus inside): > 0 for a dark lesion."""
    d = pts - center
    n = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    h, w = sm.shape

    def sample(q: np.ndarray) -> np.ndarray:
        xi = np.clip(np.rint(q[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.rint(q[:, 1]).astype(int), 0, h - 1)
        return sm[yi, xi].astype(float)

    return float(np.mean(sample(pts + r * n) - sample(pts - r * n)))


def _snap(sm: np.ndarray, pts: np.ndarray, center: np.ndarray, reach: int, polarity: float = 1.0) -> np.ndarray:
    """Move each point along its radial normal to the strongest step of the seed's polarity
    (+1: darker inside, -1: brighter inside) within reach."""
    out = pts.copy()
    h, w = sm.shape
    d = pts - center
    n = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    steps = np.arange(-reach, reach + 1)
    for i, (q, nn) in enumerate(zip(pts, n, strict=True)):
        cand = q[None, :] + steps[:, None] * nn[None, :]
        outer, inner = cand + 1.5 * nn, cand - 1.5 * nn
        xo, yo = (
            np.clip(np.rint(outer[:, 0]).astype(int), 0, w - 1),
            np.clip(np.rint(outer[:, 1]).astype(int), 0, h - 1),
        )
        xi, yi = (
            np.clip(np.rint(inner[:, 0]).astype(int), 0, w - 1),
            np.clip(np.rint(inner[:, 1]).astype(int), 0, h - 1),
        )
        score = polarity * (sm[yo, xo].astype(float) - sm[yi, xi].astype(float)) - 0.5 * np.abs(steps)
        out[i] = cand[int(np.argmax(score))]
    return out


def segment_slice(img: np.ndarray, index: int, anchors_px, p: LivewireParams | None = None) -> SliceContour:
    """Livewire on one slice from the user's (or a script's) anchors."""
    p = p or LivewireParams()
    return SliceContour(index, livewire(img, anchors_px, p), np.asarray(anchors_px, float).reshape(-1, 2), "anchors")


def propagate(
    slices: np.ndarray, seed: SliceContour, step: int, p: LivewireParams | None = None, limit: int | None = None
) -> list[SliceContour]:
    """Contours on slices seed.index + step, + 2 step, ... until the lesion ends (or ``limit`` slices)."""
    p = p or LivewireParams()
    out: list[SliceContour] = []
    prev = seed
    seed_sm = _prepare(slices[seed.index], p)
    c0 = seed.points_px.mean(axis=0)
    seed_strength = _edge_strength(seed_sm, seed.points_px.astype(float), c0)
    # a hypoechoic lesion (most carcinomas) is darker inside; follow whichever the seed shows
    polarity = 1.0 if seed_strength >= 0 else -1.0
    seed_strength *= polarity
    k = seed.index + step
    while 0 <= k < len(slices) and (limit is None or len(out) < limit):
        sm = _prepare(slices[k], p)
        center = prev.points_px.mean(axis=0)
        anchors = _snap(sm, _resample(prev.points_px, p.n_anchors), center, p.snap_px, polarity)
        try:
            cur = SliceContour(k, livewire(slices[k], anchors, p), anchors, "propagated")
        except LivewireError:
            break  # a slice Livewire cannot close ends the propagation: the slices beyond are not guessed
        strength = polarity * _edge_strength(sm, cur.points_px.astype(float), cur.points_px.mean(axis=0))
        if cur.area_px < p.min_area_px or strength < p.stop_ratio * seed_strength:
            break
        out.append(cur)
        prev = cur
        k += step
    return out
