"""Scoring sets for bench/tracking.py: recordings with ground truth, ROIs drawn systematically.

A :class:`ScoringSet` is a pre-operative recording (to build on), a live recording (to track),
the pixel size, and a truth function: the top-left position, in every live frame, that an
ROI drawn on the pre-operative recording's first frame should be tracked to (None where the
tissue under it leaves the image: such an ROI is not drawn). :func:`draw_rois` places ROIs on
a low-discrepancy (R2) sequence, so that every set gets the same, evenly spread, repeatable
kind of draw, not the lucky or unlucky one of a random seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Roi = tuple[int, int, int, int]

SMALL = (24, 28, 32, 36, 40)
LARGE = (56, 64, 72, 80)


@dataclass
class ScoringSet:
    """One world to score the tracker on."""

    name: str
    what: str
    pre: list[np.ndarray]
    t_pre: np.ndarray
    live: list[np.ndarray]
    t_live: np.ndarray
    mm_per_px: float
    truth: Callable[[Roi], np.ndarray | None]  # (len(live), 2) top-left px, or None
    region: tuple[int, int, int, int] | None = None  # where ROIs may be drawn: x0, y0, x1, y1


def draw_rois(s: ScoringSet, n: int, sizes: tuple[int, ...], max_tries: int = 20) -> list[Roi]:
    """n ROIs on tissue that stays in the image, sizes cycling through ``sizes``."""
    h_img, w_img = s.pre[0].shape
    x0, y0, x1, y1 = s.region or (0, 0, w_img, h_img)
    g = 1.32471795724474602596  # the plastic number: the R2 sequence's base
    a1, a2 = 1 / g, 1 / g**2
    rois: list[Roi] = []
    i = 0
    while len(rois) < n and i < n * max_tries:
        w = sizes[len(rois) % len(sizes)]
        u, v = (0.5 + a1 * i) % 1.0, (0.5 + a2 * i) % 1.0
        i += 1
        x = int(x0 + u * max(1, x1 - x0 - w))
        y = int(y0 + v * max(1, y1 - y0 - w))
        roi = (x, y, w, w)
        if x + w > w_img or y + w > h_img or float(s.pre[0][y : y + w, x : x + w].std()) < 2.0:
            continue  # not tissue (outside the sector, black)
        if s.truth(roi) is None:
            continue  # the tissue leaves the image: not an ROI an operator could draw
        rois.append(roi)
    return rois


def score(errors: list[np.ndarray], refused: int, frames_per_roi: int, miss_mm: float = 1.5) -> dict:
    """Per-set figures: misses count refused ROIs (every frame missed) and untrusted frames."""
    n_roi = len(errors) + refused
    if n_roi == 0:
        return {"rois": 0}
    e = np.concatenate(errors) if errors else np.zeros(0)
    fin = e[np.isfinite(e)]
    missed = int((e > miss_mm).sum()) + refused * frames_per_roi
    frames = int(e.size) + refused * frames_per_roi
    return {
        "rois": n_roi,
        "refused": refused,
        "frames": frames,
        "miss_rate_pct": 100.0 * missed / max(frames, 1),
        "untrusted_pct": 100.0 * float((~np.isfinite(e)).sum()) / max(e.size, 1),
        "mean_mm": float(fin.mean()) if fin.size else None,
        "p95_mm": float(np.percentile(fin, 95)) if fin.size else None,
        "largest_trusted_error_mm": float(fin.max()) if fin.size else None,
        "trusted_over_2_5mm": int((fin > 2.5).sum()),
    }
