"""Pasting one tracked 2-D frame into a voxel grid, as PLUS's vtkPlusPasteSliceIntoVolume does.

The method is forward (pixel-driven): every kept pixel of the frame is mapped to volume index
space and written into the voxel it lands on (nearest neighbour) or spread over the eight
voxels around it with trilinear weights (linear), combined with what is there by the
compounding mode: LATEST (the last write wins), MAXIMUM, or MEAN (a running weighted mean with
an accumulation buffer, 256 per whole pixel, saturating at 65535).

To reproduce PLUS's volumes voxel for voxel we follow its "full optimisation" arithmetic: the
pixel-to-voxel matrix is held in fixed point with 14 fraction bits (``fixed.h``), positions
are exact integer sums of it, rounding is ``floor(x + 0.5)``, trilinear weights are fixed-point
products rounded at each step, and a corner counts for LATEST/MAXIMUM only with a weight of at
least 1/8. The pixel order (rows top to bottom, pixels left to right, corners 7..0) decides
LATEST and MEAN; we keep it by processing the k-th write to each voxel in round k.

Which pixels are kept: the clip rectangle (origin..origin+size, both ends inclusive, as PLUS's
``GetClipExtent``), the fan (two lines from the fan origin at the fan angles, between the start
and stop radius, each edge rounded inward as PLUS does), and pixels at or above the rejection
threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from niuts_daemon.volume.plusconfig import ReconParams

FRAC = 14  # fraction bits of PLUS's fixed-point type
ONE = 1 << FRAC
HALF = 1 << (FRAC - 1)
MIN_WEIGHT = ONE >> 3  # 0.125: a corner gets LATEST/MAXIMUM writes only at this weight or more
ACC_ONE = 256  # accumulation of one whole pixel
ACC_MAX = 65535
ACC_THRESHOLD = ACC_MAX - ACC_ONE


@dataclass
class Grid:
    """The output: voxels (z, y, x) and the accumulation buffer, with origin and spacing in mm."""

    data: np.ndarray  # (nz, ny, nx) uint8
    acc: np.ndarray  # (nz, ny, nx) uint16
    origin: np.ndarray  # (3,) mm, of voxel (0, 0, 0)
    spacing: np.ndarray  # (3,) mm

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Voxel counts along x, y, z."""
        return int(self.data.shape[2]), int(self.data.shape[1]), int(self.data.shape[0])


def _floor_tol(v: float) -> int:
    # PLUS's Floor adds 2^-17 so that values a hair under an integer count as that integer
    return math.floor(v + 7.62939453125e-06)


def _ceil_tol(v: float) -> int:
    return -_floor_tol(-v)


def pixel_mask(params: ReconParams, height: int, width: int) -> np.ndarray:
    """(height, width) booleans: the pixels the clip rectangle and the fan let through."""
    if params.clip_size[0] > 0 and params.clip_size[1] > 0:
        x0, y0 = params.clip_origin
        x1, y1 = x0 + params.clip_size[0], y0 + params.clip_size[1]
    else:  # PLUS then clips to (0, 0) .. (width - 1, height - 1): the frame's own extent
        x0, y0, x1, y1 = 0, 0, width - 1, height - 1
    x0, x1 = sorted((x0, x1))
    y0, y1 = sorted((y0, y1))
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, width - 1), min(y1, height - 1)
    mask = np.zeros((height, width), dtype=bool)
    if x0 > x1 or y0 > y1:
        return mask
    mask[y0 : y1 + 1, x0 : x1 + 1] = True
    if not params.fan_clipping:
        return mask
    ox, oy = params.fan_origin_px
    tl, tr = sorted(math.tan(math.radians(a)) for a in params.fan_angles_deg)
    r_start2, r_stop2 = params.fan_radius_start_px**2, params.fan_radius_stop_px**2
    xs = np.arange(width)
    for row in range(y0, y1 + 1):
        y = row - oy
        start, end = _ceil_tol(tl * y + ox + 1), _floor_tol(tr * y + ox - 1)
        d2 = r_stop2 - y * y
        if d2 < 0:
            mask[row] = False
            continue
        d = math.sqrt(d2)
        start, end = max(start, _ceil_tol(ox - d + 1)), min(end, _floor_tol(ox + d - 1))
        keep = (xs >= start) & (xs <= end)
        s2 = r_start2 - y * y
        if s2 > 0:  # near the transducer: the middle of the row lies inside the start radius
            s = math.sqrt(s2)
            keep &= ~((xs >= _ceil_tol(ox - s + 1)) & (xs <= _floor_tol(ox + s - 1)))
        mask[row] &= keep
    return mask


def to_fixed(matrix: np.ndarray) -> np.ndarray:
    """A float matrix in PLUS's fixed point (round half to even, as its conversion does)."""
    return np.rint(np.asarray(matrix, dtype=float) * ONE).astype(np.int64)


def _positions(pix_to_vox: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-point voxel positions (n, 3) of the kept pixels, in row-major pixel order, and their flat index."""
    m = to_fixed(pix_to_vox)
    rows, cols = np.nonzero(mask)  # row-major: PLUS's pixel order
    pos = m[:3, 3][None, :] + rows[:, None] * m[:3, 1][None, :] + cols[:, None] * m[:3, 0][None, :]
    return pos, rows * mask.shape[1] + cols


def _ranks(keys: np.ndarray) -> np.ndarray:
    """For each event, how many earlier events have the same key (0 for the first)."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    starts = np.r_[0, np.flatnonzero(sk[1:] != sk[:-1]) + 1]
    run = np.zeros(sk.size, dtype=np.int64)
    run[starts[1:]] = starts[1:] - starts[:-1]
    first = np.cumsum(run)
    ranks = np.empty(sk.size, dtype=np.int64)
    ranks[order] = np.arange(sk.size) - first
    return ranks


def _last_wins(flat: np.ndarray, vox: np.ndarray, val: np.ndarray) -> np.ndarray:
    """Write val at vox so that, where a voxel repeats, the last event wins; return the winners' voxels."""
    last = np.full(flat.size, -1, dtype=np.int64)
    np.maximum.at(last, vox, np.arange(vox.size))
    win = last[vox] == np.arange(vox.size)
    flat[vox[win]] = val[win]
    return vox[win]


def paste_frame(grid: Grid, image: np.ndarray, pix_to_vox: np.ndarray, mask: np.ndarray, params: ReconParams) -> int:
    """Paste one frame (H, W uint8) through the 4x4 pixel-to-voxel-index matrix; return pixels used."""
    keep = mask
    if params.pixel_rejection_threshold is not None:
        keep = keep & (image >= params.pixel_rejection_threshold)
    pos, pix = _positions(pix_to_vox, keep)
    vals = image.reshape(-1)[pix].astype(np.int64)
    nx, ny, nz = grid.shape_xyz
    lim = np.array([nx - 1, ny - 1, nz - 1])
    if params.interpolation == "NEAREST_NEIGHBOR":
        idx = (pos + HALF) >> FRAC
        ok = np.all((idx >= 0) & (idx <= lim), axis=1)
        idx, vals = idx[ok], vals[ok]
        vox = (idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0]
        weights = np.full(vox.size, ONE, dtype=np.int64)
    else:
        base = pos >> FRAC
        frac = pos - (base << FRAC)
        upper = base + (frac != 0)
        ok = np.all((base >= 0) & (upper <= lim), axis=1)
        base, frac, vals = base[ok], frac[ok], vals[ok]
        fx, fy, fz = frac[:, 0], frac[:, 1], frac[:, 2]
        rx, ry, rz = ONE - fx, ONE - fy, ONE - fz

        def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return (a * b + HALF) >> FRAC

        ryrz, ryfz, fyrz, fyfz = mul(ry, rz), mul(ry, fz), mul(fy, rz), mul(fy, fz)
        # PLUS's corner j: bit 2 = x upper, bit 1 = y upper, bit 0 = z upper; visited j = 7 .. 0
        w = [mul(rx, ryrz), mul(rx, ryfz), mul(rx, fyrz), mul(rx, fyfz)]
        w += [mul(fx, ryrz), mul(fx, ryfz), mul(fx, fyrz), mul(fx, fyfz)]
        vox_c, w_c = [], []
        for j in range(7, -1, -1):
            cx, cy, cz = base[:, 0] + (j >> 2 & 1), base[:, 1] + (j >> 1 & 1), base[:, 2] + (j & 1)
            vox_c.append((cz * ny + cy) * nx + cx)
            w_c.append(w[j])
        vox = np.stack(vox_c, axis=1).reshape(-1)  # pixel-major, corners 7..0 within a pixel
        weights = np.stack(w_c, axis=1).reshape(-1)
        vals = np.repeat(vals, 8)
        live = weights != 0
        vox, weights, vals = vox[live], weights[live], vals[live]
    _compound(grid, vox, vals, weights, params)
    return int(np.count_nonzero(ok))


def _compound(grid: Grid, vox: np.ndarray, vals: np.ndarray, w: np.ndarray, params: ReconParams) -> None:
    flat = grid.data.reshape(-1)
    acc = grid.acc.reshape(-1)
    nearest = params.interpolation == "NEAREST_NEIGHBOR"
    if params.compounding in ("LATEST", "MAXIMUM"):
        sel = w >= MIN_WEIGHT
        vox, vals, w = vox[sel], vals[sel], w[sel]
        if params.compounding == "MAXIMUM":
            # a voxel's accumulation comes from its last raising write; for the output only the maximum matters
            np.maximum.at(flat, vox, vals.astype(flat.dtype))
            acc[vox] = ACC_ONE if nearest else np.minimum(ACC_MAX, (w * ACC_ONE + HALF) >> FRAC)
        else:
            won = _last_wins(flat, vox, vals.astype(flat.dtype))
            acc[won] = ACC_ONE if nearest else 0
            if not nearest:
                aw = np.zeros(flat.size, dtype=np.int64)
                _last_wins(aw, vox, (w * ACC_ONE + HALF) >> FRAC)
                acc[won] = aw[won]
        return
    # MEAN: a running mean, so order matters: the k-th write to each voxel happens in round k
    ranks = _ranks(vox)
    for k in range(int(ranks.max(initial=-1)) + 1):
        s = ranks == k
        v, x, f = vox[s], vals[s], w[s]
        a, o = acc[v].astype(np.int64), flat[v].astype(np.int64)
        if nearest:
            room = a <= ACC_THRESHOLD
            newa = a + ACC_ONE
            out = np.where(room, (x * ACC_ONE + o * a) // np.maximum(newa, 1), (0.99609375 * x + 0.00390625 * o))
            flat[v] = out.astype(flat.dtype)
            acc[v] = np.where(room, np.minimum(newa, ACC_MAX), a)
        else:
            r = np.rint(a / ACC_ONE * ONE).astype(np.int64)  # fixed(acc / 256.0)
            tot = f + r
            num = f * x + r * o
            q = np.rint(num / np.maximum(tot, 1) * ONE).astype(np.int64)  # fixed division
            flat[v] = np.clip((q + HALF) >> FRAC, 0, 255).astype(flat.dtype)
            newa = tot * ACC_ONE
            acc[v] = np.where(newa >= ACC_MAX * ONE, ACC_MAX, (newa + HALF) >> FRAC)
