"""Pixel spacing (``I_xi_U`` of eq. 5, mm per pixel) from known distances in an image.

Each measurement is two image points known to be ``d`` mm apart (two wires of a phantom, a
ruler's marks). With one measurement, or several along one direction, the spacing is taken as
isotropic: the least-squares ``s`` of ``d = s |p2 - p1|``. With measurements in at least two
directions the two axes get their own scale: ``d^2 = sx^2 dx^2 + sy^2 dy^2`` is linear in
``(sx^2, sy^2)``. Points can be refined to the echo's intensity-weighted centroid first
(:func:`refine_point`), so a click a few pixels off does not matter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from niuts_daemon.calibration.phantom import CalibrationError

# conditioning of the (dx^2, dy^2) system above which the directions are too alike for two scales
MAX_CONDITION = 50.0


@dataclass
class Spacing:
    """Spacing (mm/px) per image axis, whether it was fitted per axis, and each measurement's residual (mm)."""

    x_mm: float
    y_mm: float
    per_axis: bool
    residuals_mm: list[float]

    def summary(self) -> dict:
        """JSON-ready."""
        return {
            "spacing_mm": [self.x_mm, self.y_mm],
            "per_axis": self.per_axis,
            "residuals_mm": self.residuals_mm,
            "max_residual_mm": max(abs(r) for r in self.residuals_mm),
        }


def from_distances(pairs: list[tuple[float, float, float, float, float]]) -> Spacing:
    """Spacing from measurements (x1, y1, x2, y2, distance_mm)."""
    if not pairs:
        raise CalibrationError("spacing: no measurement (give at least one pair of points with their distance)")
    a = np.asarray(pairs, float)
    if a.ndim != 2 or a.shape[1] != 5:
        raise CalibrationError("spacing: each measurement is X1,Y1,X2,Y2,MM")
    d_px = a[:, 2:4] - a[:, 0:2]
    dist = a[:, 4]
    n_px = np.linalg.norm(d_px, axis=1)
    if np.any(n_px < 1.0):
        i = int(np.flatnonzero(n_px < 1.0)[0])
        raise CalibrationError(f"spacing: measurement {i + 1}: its two points are less than 1 px apart")
    if np.any(dist <= 0):
        i = int(np.flatnonzero(dist <= 0)[0])
        raise CalibrationError(f"spacing: measurement {i + 1}: the distance must be positive (got {dist[i]} mm)")
    m = d_px**2
    per_axis = len(a) >= 2 and np.linalg.cond(m) < MAX_CONDITION
    if per_axis:
        sq, *_ = np.linalg.lstsq(m, dist**2, rcond=None)
        if np.any(sq <= 0):
            raise CalibrationError("spacing: the measurements contradict each other (a negative squared scale)")
        sx, sy = float(np.sqrt(sq[0])), float(np.sqrt(sq[1]))
    else:
        s = float(n_px @ dist / (n_px @ n_px))
        sx = sy = s
    pred = np.hypot(d_px[:, 0] * sx, d_px[:, 1] * sy)
    return Spacing(sx, sy, bool(per_axis), (pred - dist).tolist())


def refine_point(image: np.ndarray, x: float, y: float, radius_px: int = 8) -> tuple[float, float]:
    """The intensity-weighted centroid of the bright part (above the window's midpoint) around (x, y)."""
    h, w = image.shape[:2]
    x0, x1 = max(0, int(x) - radius_px), min(w, int(x) + radius_px + 1)
    y0, y1 = max(0, int(y) - radius_px), min(h, int(y) + radius_px + 1)
    win = image[y0:y1, x0:x1].astype(float)
    if win.size == 0:
        raise CalibrationError(f"spacing: point ({x}, {y}) is outside the {w}x{h} image")
    lo, hi = win.min(), win.max()
    if hi <= lo:
        raise CalibrationError(f"spacing: no echo near ({x:.1f}, {y:.1f}): the image is flat there")
    wts = np.clip(win - (lo + hi) / 2, 0, None)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return float((wts * xx).sum() / wts.sum()), float((wts * yy).sum() / wts.sum())
