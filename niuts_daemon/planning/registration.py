"""The live image against the planning scan: has the tissue moved since the plan was made?

An absolute plan's spots are where the lesion was in the planning scan (the volume the robot's
linear scan built, in the base frame). Monitoring each spot against its own first frame (the
per-spot reference, ``target.plan_reference = "spot"``) sees a patient who moves *during* a
spot, not one who moved *between* spots or since the scan: every spot would be trusted where
the lesion no longer is. So when a spot's reference is taken, the live frame is also compared
with the planning volume resliced on that frame's own pixel grid, at the pose the robot had at
the frame's capture (:func:`reslice`; the volume's voxels are base-frame mm, the frame's pixels
go to base through the same chain that built the volume):

* the live ROI is searched in the resliced plane (normalised correlation, OpenCV's
  ``matchTemplate``, parabolic sub-pixel peak) within ``search_mm`` of where it should be;
* the tissue's in-plane displacement since the scan is the peak's offset from the ROI, in base
  mm; out of the plane the speckle decorrelates and the score falls;
* the check fails (power waits at this spot) when the ROI leaves the scanned volume, the score
  is under the threshold, or the displacement is more than the budget (the cycle counts it
  against the power law's limit together with the drift seen during the spot).

The volume is coarser than the frame (0.5 mm voxels against 0.3 mm pixels) and linearly
interpolated, so the live ROI is smoothed to the volume's resolution before it is matched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from niuts_daemon.tracking.ncc import subpixel
from niuts_daemon.volume.io import Volume

#: what a planning scan may be: voxels this size (mm), at most this many of them
SPACING_MM = (0.01, 10.0)
MAX_VOXELS = 400_000_000


def planning_volume_problem(vol: Volume) -> str:
    """Why ``vol`` cannot be a planning scan ("" when it can): 3-D, finite, a sane voxel size,
    an orthonormal direction, not absurdly large."""
    shape = np.shape(vol.data)
    if len(shape) != 3 or min(shape) < 2:
        return f"not a 3-D volume (shape {shape})"
    if int(np.prod(shape)) > MAX_VOXELS:
        return f"{int(np.prod(shape))} voxels, over {MAX_VOXELS}"
    if not np.issubdtype(np.asarray(vol.data).dtype, np.number):
        return f"voxels of type {np.asarray(vol.data).dtype}, not numbers"
    sp = np.asarray(vol.spacing, dtype=float)
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or not np.all((sp >= SPACING_MM[0]) & (sp <= SPACING_MM[1])):
        return f"voxel spacing {sp.tolist()} mm, not 3 values within {SPACING_MM[0]}-{SPACING_MM[1]} mm"
    origin = np.asarray(vol.origin, dtype=float)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        return f"origin {origin.tolist()} is not 3 finite values"
    rot = np.asarray(vol.direction, dtype=float)
    if rot.shape != (3, 3) or not np.all(np.isfinite(rot)) or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3):
        return "its direction matrix is not orthonormal"
    return ""


def reslice(vol: Volume, pix_to_base: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """The volume sampled (trilinear) at pixels x0..x0+w-1, y0..y0+h-1 of an image whose pixel
    (x, y) is at ``pix_to_base @ (x, y, 0, 1)`` mm; NaN where a pixel is outside the volume."""
    xs, ys = np.meshgrid(np.arange(x0, x0 + w, dtype=float), np.arange(y0, y0 + h, dtype=float))
    m = vol.world_to_index() @ np.asarray(pix_to_base, dtype=float)  # pixel -> voxel index (x, y, z)
    idx = m[:3, :2] @ np.stack([xs.ravel(), ys.ravel()]) + m[:3, 3:4]
    nz, ny, nx = vol.data.shape
    lo = np.floor(idx).astype(np.int64)
    f = (idx - lo).astype(np.float32)
    inside = np.all((lo >= 0) & (lo + 1 < np.array([[nx], [ny], [nz]])), axis=0)
    lo = np.where(inside, lo, 0)
    # one gather of the 8 corners from the flat voxels (the volume itself is never converted)
    base = (lo[2] * ny + lo[1]) * nx + lo[0]
    corner = np.array([(dz * ny + dy) * nx + dx for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
    vals = np.ravel(vol.data).take(base[None, :] + corner[:, None]).astype(np.float32)
    fx, fy, fz = f
    wx = np.stack([1 - fx, fx])
    wy = np.stack([1 - fy, fy])
    wz = np.stack([1 - fz, fz])
    wgt = (wz[:, None, None, :] * wy[None, :, None, :] * wx[None, None, :, :]).reshape(8, -1)
    out = (vals * wgt).sum(axis=0)
    out[~inside] = np.nan
    return out.reshape(h, w)


def _runs(flags) -> tuple[int, int] | None:
    """The longest run of True (start, end), or None."""
    best, start = None, None
    for k, v in enumerate([*np.asarray(flags, dtype=bool).tolist(), False]):
        if v and start is None:
            start = k
        elif not v and start is not None:
            if best is None or k - start > best[1] - best[0]:
                best = (start, k)
            start = None
    return best


def _block(ok: np.ndarray) -> tuple[int, int, int, int] | None:
    """Rows i0:i1 and columns j0:j1 of ``ok`` that are all True, at least half of each way
    (whole rows first, then whole columns), or None."""
    h, w = ok.shape
    rows = _runs(ok.all(axis=1))
    if rows is not None and rows[1] - rows[0] >= h // 2:
        cols = _runs(ok[rows[0] : rows[1]].all(axis=0))
        if cols is not None and cols[1] - cols[0] >= w // 2:
            return rows[0], rows[1], cols[0], cols[1]
    cols = _runs(ok.all(axis=0))
    if cols is not None and cols[1] - cols[0] >= w // 2:
        rows = _runs(ok[:, cols[0] : cols[1]].all(axis=1))
        if rows is not None and rows[1] - rows[0] >= h // 2:
            return rows[0], rows[1], cols[0], cols[1]
    return None


@dataclass(frozen=True)
class PlanMatch:
    """The live ROI against the planning scan: the correlation at the best match, the tissue's
    in-plane displacement since the scan (base frame, mm), and why it fails ("" when it holds)."""

    score: float
    displacement_mm: np.ndarray | None
    why: str = ""

    @property
    def ok(self) -> bool:
        """The check holds."""
        return not self.why

    @property
    def moved_mm(self) -> float:
        """How far the tissue moved in the plane (inf when unknown)."""
        return math.inf if self.displacement_mm is None else float(np.linalg.norm(self.displacement_mm))


def match_planning(
    vol: Volume,
    image: np.ndarray,
    roi: tuple[int, int, int, int],
    pix_to_base: np.ndarray,
    spacing_mm: tuple[float, float],
    search_mm: float,
    min_score: float,
    budget_mm: float,
) -> PlanMatch:
    """Search the frame's ROI (x, y, w, h px) in the planning volume resliced on the frame's
    grid within ``search_mm``; fail under ``min_score`` or beyond ``budget_mm`` of displacement."""
    x, y, w, h = (int(v) for v in roi)
    s = max(1, int(math.ceil(search_mm / min(spacing_mm))))
    if not (0 <= x and 0 <= y and x + w <= image.shape[1] and y + h <= image.shape[0]):
        return PlanMatch(math.nan, None, f"the ROI {roi} does not fit the frame {image.shape[1]}x{image.shape[0]}")
    full = reslice(vol, pix_to_base, x - s, y - s, w + 2 * s, h + 2 * s)
    # the part of the ROI whose whole search reach lies in the scanned volume (the scan ends at
    # the image's depth and at its sweep's ends): ROI pixel (i, j) searches region (i..i+2s, j..j+2s)
    known = (~np.isnan(full)).astype(np.uint8)
    ok = cv2.erode(known, np.ones((2 * s + 1, 2 * s + 1), np.uint8))[s : s + h, s : s + w].astype(bool)
    span = _block(ok)
    if span is None:
        return PlanMatch(math.nan, None, "the ROI and its search reach leave the planning scan's volume")
    i0, i1, j0, j1 = span
    region = np.ascontiguousarray(full[i0 : i1 + 2 * s, j0 : j1 + 2 * s])
    if float(np.mean(region == 0)) > 0.5:  # PLUS's and our reconstruction's empty voxels are 0
        return PlanMatch(math.nan, None, "the planning scan has no data at the ROI (its voxels there are empty)")
    sigma = 0.5 * float(np.min(vol.spacing)) / min(spacing_mm)  # the live speckle at the volume's resolution
    raw = image[y + i0 : y + i1, x + j0 : x + j1].astype(np.float32)
    patch = np.asarray(cv2.GaussianBlur(raw, (0, 0), sigma) if sigma > 0.3 else raw, dtype=np.float32)
    if float(patch.std()) < 1e-3 or float(region.std()) < 1e-3:
        return PlanMatch(math.nan, None, "no texture to match (the ROI or the planning scan there is uniform)")
    scores = cv2.matchTemplate(region, patch, cv2.TM_CCOEFF_NORMED)
    _, best, _, (bx, by) = cv2.minMaxLoc(scores)
    px, py = subpixel(scores, bx, by, best)
    # live(p) = plan(p - d): the live ROI at r matches the scan at r - d, i.e. at s - d in the region
    d_px = np.array([s - px, s - py, 0.0])
    disp = np.asarray(pix_to_base, dtype=float)[:3, :3] @ d_px
    m = PlanMatch(float(best), disp)
    if not math.isfinite(best) or best < min_score:
        return PlanMatch(
            float(best), disp, f"the live image matches the planning scan at {best:.2f}, under {min_score:g}"
        )
    if max(abs(s - px), abs(s - py)) >= s - 0.5:
        return PlanMatch(
            float(best),
            disp,
            f"the tissue moved {m.moved_mm:.2f} mm or more from the planning scan (the edge of the {search_mm:g} mm search)",
        )
    if m.moved_mm > budget_mm:
        return PlanMatch(
            float(best),
            disp,
            f"the tissue moved {m.moved_mm:.2f} mm from the planning scan (budget {budget_mm:.2f} mm)",
        )
    return m
