"""Template tracking in one plane: normalised correlation (NIUTS paper eq. 1-3).

This is the *plain* tracker: the original template cut from the first frame, matched with
``cv2.TM_CCOEFF_NORMED`` in a window around the last position, parabolic sub-pixel peak,
the peak correlation as the confidence. Issue 4 adds the robust template and prediction.

Every function here is pure: state in, new state out, no I/O. Positions are the sub-pixel
top-left corner of the template (the ROI's convention), in pixels of the plane's image.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np

from niuts_daemon.tracking.ncc import clip_box, search_box, subpixel

TrackState = Literal["tracking", "lost", "reacquiring"]


@dataclass(frozen=True, slots=True)
class Template:
    """A template image (float32), its optional mask, and where it was cut from."""

    image: np.ndarray
    origin: tuple[int, int]
    mask: np.ndarray | None = None
    coarse: np.ndarray | None = None  # half-resolution copy for the whole-frame search

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in px."""
        h, w = self.image.shape
        return w, h

    @classmethod
    def from_roi(cls, image: np.ndarray, roi: tuple[int, int, int, int]) -> Template:
        """Cut the template out of an 8-bit frame (the paper's original template T_org)."""
        x, y, w, h = roi
        if x < 0 or y < 0 or x + w > image.shape[1] or y + h > image.shape[0]:
            raise ValueError(f"ROI {roi} outside the {image.shape[1]}x{image.shape[0]} frame")
        t = np.ascontiguousarray(image[y : y + h, x : x + w], dtype=np.uint8)
        if float(t.std()) < 1e-3:
            raise ValueError(f"ROI {roi} is constant: nothing to track")
        t.flags.writeable = False
        small = cv2.pyrDown(t)
        small.flags.writeable = False
        return cls(t, (x, y), None, small)


@dataclass(frozen=True, slots=True)
class PlaneTrack:
    """The tracker's output and memory for one plane after one frame.

    ``pos`` is None whenever the position is not trusted (a lost target has no position);
    ``last_pos`` is where the next search is centred.
    """

    state: TrackState
    pos: tuple[float, float] | None
    score: float
    last_pos: tuple[float, float]
    consistent: int = 0

    @property
    def trusted(self) -> bool:
        """A position the power law may use."""
        return self.state == "tracking" and self.pos is not None

    def center(self, template: Template) -> tuple[float, float] | None:
        """Sub-pixel centre of the matched template (pixel-index coordinates), or None."""
        if self.pos is None:
            return None
        w, h = template.size
        return self.pos[0] + (w - 1) / 2.0, self.pos[1] + (h - 1) / 2.0


@dataclass(frozen=True, slots=True)
class TrackParams:
    """Tracker parameters (from :class:`~niuts_daemon.config.TrackingConfig` and the target)."""

    search_radius_px: int
    min_correlation: float
    max_jump_px: float
    reacquire_frames: int


def match(image: np.ndarray, template: Template, window: tuple[int, int, int, int] | None = None):
    """Best match of the template in ``image`` (optionally within a window x0, y0, x1, y1
    of top-left positions, inclusive). Returns (x, y, score) with sub-pixel x, y, or None
    when no finite score exists. Non-finite scores (constant patches under a mask) are never
    a match: they are set to -1 before the peak search.
    """
    w, h = template.size
    H, W = image.shape
    wx0, wy0, wx1, wy1 = window or (0, 0, W - w, H - h)
    box = clip_box(wx0, wy0, wx1, wy1, image.shape, (h, w))
    if box is None:
        return None
    x0, y0, x1, y1 = box
    region = image[y0 : y1 + h, x0 : x1 + w]
    if region.dtype != template.image.dtype:
        region = region.astype(template.image.dtype)
    if template.mask is not None:
        scores = cv2.matchTemplate(region, template.image, cv2.TM_CCOEFF_NORMED, mask=template.mask)
    else:
        scores = cv2.matchTemplate(region, template.image, cv2.TM_CCOEFF_NORMED)
    bad = ~np.isfinite(scores)
    if bad.all():
        return None
    if bad.any():
        scores[bad] = -1.0
    _, best, _, (bx, by) = cv2.minMaxLoc(scores)
    x, y = subpixel(scores, bx, by, best)
    return x0 + x, y0 + y, float(best)


def search_frame(image: np.ndarray, template: Template):
    """Whole-frame search, coarse to fine: match at half resolution, then refine at full
    resolution in a +-3 px window around the coarse peak. Returns (x, y, score) or None."""
    if template.coarse is None or template.mask is not None:
        return match(image, template)
    small = cv2.pyrDown(image)
    coarse = match(small, Template(template.coarse, (0, 0)))
    if coarse is None:
        return None
    cx, cy = 2 * coarse[0], 2 * coarse[1]
    return match(image, template, (int(cx) - 3, int(cy) - 3, int(cx) + 4, int(cy) + 4))


def start(template: Template) -> PlaneTrack:
    """The track state right after the template was cut: tracking at its origin."""
    o = (float(template.origin[0]), float(template.origin[1]))
    return PlaneTrack("tracking", o, 1.0, o, 0)


def step(prev: PlaneTrack, image: np.ndarray, template: Template, p: TrackParams) -> PlaneTrack:
    """Track the template in one new frame."""
    r = p.search_radius_px
    if prev.state == "tracking":
        cx, cy = prev.last_pos
        box = search_box(cx, cy, r, image.shape, template.image.shape)
        m = None if box is None else match(image, template, box)
        if m is None or m[2] < p.min_correlation:
            return replace(prev, state="lost", pos=None, score=m[2] if m else float("nan"), consistent=0)
        x, y, s = m
        if np.hypot(x - cx, y - cy) > p.max_jump_px:
            return replace(prev, state="lost", pos=None, score=s, consistent=0)
        return PlaneTrack("tracking", (x, y), s, (x, y), 0)
    # lost or re-acquiring: search the whole frame, trust only after consistent frames
    m = search_frame(image, template)
    if m is None or m[2] < p.min_correlation:
        return PlaneTrack("lost", None, m[2] if m else float("nan"), prev.last_pos, 0)
    x, y, s = m
    consistent = (
        prev.consistent + 1
        if (prev.state == "reacquiring" and np.hypot(x - prev.last_pos[0], y - prev.last_pos[1]) <= p.max_jump_px)
        else 1
    )
    if consistent >= p.reacquire_frames:
        return PlaneTrack("tracking", (x, y), s, (x, y), 0)
    return PlaneTrack("reacquiring", None, s, (x, y), consistent)
