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


def _positions(pix_to_vox: np.ndarray, mask: np.ndarray) -> list[np.ndarray]:
    """Fixed-point voxel positions (x, y, z arrays) of the kept pixels, in row-major pixel order."""
    m = to_fixed(pix_to_vox)
    h, w = mask.shape
    rows = np.arange(h, dtype=np.int32)[:, None]
    cols = np.arange(w, dtype=np.int32)[None, :]
    return [(np.int32(m[c, 3]) + rows * np.int32(m[c, 1]) + cols * np.int32(m[c, 0]))[mask] for c in range(3)]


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


def paste_frame(grid: Grid, image: np.ndarray, pix_to_vox: np.ndarray, mask: np.ndarray, params: ReconParams) -> int:
    """Paste one frame (H, W uint8) through the 4x4 pixel-to-voxel-index matrix; return pixels used."""
    keep = mask
    if params.pixel_rejection_threshold is not None:
        keep = keep & (image >= params.pixel_rejection_threshold)
    px, py, pz = _positions(pix_to_vox, keep)
    vals = image[keep]
    nx, ny, nz = grid.shape_xyz
    if params.interpolation == "NEAREST_NEIGHBOR":
        ix, iy, iz = (px + HALF) >> FRAC, (py + HALF) >> FRAC, (pz + HALF) >> FRAC
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
        vox = (iz[ok].astype(np.int64) * ny + iy[ok]) * nx + ix[ok]
        order = np.arange(vox.size, dtype=np.int64)  # PLUS's write order
        _compound(grid, vox, vals[ok], np.full(vox.size, ONE, dtype=np.int32), order, params)
        return int(vox.size)
    bx, by, bz = px >> FRAC, py >> FRAC, pz >> FRAC
    fx, fy, fz = px & (ONE - 1), py & (ONE - 1), pz & (ONE - 1)
    ok = (bx >= 0) & (by >= 0) & (bz >= 0)
    ok &= (bx + (fx != 0) < nx) & (by + (fy != 0) < ny) & (bz + (fz != 0) < nz)
    bx, by, bz, fx, fy, fz, vals = bx[ok], by[ok], bz[ok], fx[ok], fy[ok], fz[ok], vals[ok]
    rx, ry, rz = ONE - fx, ONE - fy, ONE - fz

    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return (a * b + HALF) >> FRAC  # fixed-point product, rounded (fits in int32: both <= 2^14)

    yz = {(0, 0): mul(ry, rz), (0, 1): mul(ry, fz), (1, 0): mul(fy, rz), (1, 1): mul(fy, fz)}
    idx_t: type[np.signedinteger] = np.int32 if nx * ny * nz < 2**31 else np.int64  # half the memory traffic
    base: np.ndarray = (bz.astype(idx_t) * ny + by) * nx + bx
    ordered = params.compounding != "MAXIMUM"  # only LATEST and MEAN depend on the write order
    pix = np.arange(bx.size, dtype=np.int64) * 8 if ordered else None
    # only corners that can change the output: weight >= 1/8 for LATEST/MAXIMUM, any for MEAN
    floor_w = 1 if params.compounding == "MEAN" else MIN_WEIGHT
    vox_l, val_l, w_l, key_l = [], [], [], []
    for j in range(8):  # PLUS's corner j: bit 2 x upper, bit 1 y upper, bit 0 z upper; visited 7 .. 0
        ux, uy, uz = j >> 2 & 1, j >> 1 & 1, j & 1
        w = mul(fx if ux else rx, yz[(uy, uz)])
        sel = w >= floor_w
        vox_l.append(base[sel] + (uz * ny + uy) * nx + ux)
        val_l.append(vals[sel])
        w_l.append(w[sel])
        if pix is not None:
            key_l.append(pix[sel] + (7 - j))
    key = np.concatenate(key_l) if key_l else np.zeros(0, np.int64)
    _compound(grid, np.concatenate(vox_l), np.concatenate(val_l), np.concatenate(w_l), key, params)
    return int(bx.size)


def _compound(
    grid: Grid, vox: np.ndarray, vals: np.ndarray, w: np.ndarray, key: np.ndarray, params: ReconParams
) -> None:
    """Combine the writes (voxel, value, fixed-point weight, write order) into the grid."""
    flat = grid.data.reshape(-1)
    acc = grid.acc.reshape(-1)
    nearest = params.interpolation == "NEAREST_NEIGHBOR"
    if params.compounding == "MAXIMUM":
        np.maximum.at(flat, vox, vals.astype(flat.dtype))
        # the accumulation only marks written voxels (the hole filler reads it); its exact value is PLUS's last raise
        acc[vox] = ACC_ONE if nearest else np.minimum(ACC_MAX, (w.astype(np.int64) * ACC_ONE + HALF) >> FRAC)
        return
    if params.compounding == "LATEST":
        last = np.full(flat.size, -1, dtype=np.int64)
        np.maximum.at(last, vox, key)
        win = last[vox] == key
        flat[vox[win]] = vals[win]
        acc[vox[win]] = ACC_ONE if nearest else np.minimum(ACC_MAX, (w[win].astype(np.int64) * ACC_ONE + HALF) >> FRAC)
        return
    # MEAN: a running mean, so order matters: the k-th write to each voxel happens in round k
    o = np.argsort(key, kind="stable")
    vox, vals, w = vox[o], vals[o].astype(np.int64), w[o].astype(np.int64)
    ranks = _ranks(vox)
    for k in range(int(ranks.max(initial=-1)) + 1):
        s = ranks == k
        v, x, f = vox[s], vals[s], w[s]
        a, old = acc[v].astype(np.int64), flat[v].astype(np.int64)
        if nearest:
            room = a <= ACC_THRESHOLD
            newa = a + ACC_ONE
            out = np.where(room, (x * ACC_ONE + old * a) // newa, (0.99609375 * x + 0.00390625 * old).astype(np.int64))
            flat[v] = out.astype(flat.dtype)
            acc[v] = np.where(room, np.minimum(newa, ACC_MAX), a)
        else:
            r = np.rint(a / ACC_ONE * ONE).astype(np.int64)  # fixed(acc / 256.0)
            tot = f + r
            q = np.rint((f * x + r * old) / tot * ONE).astype(np.int64)  # fixed division, rounded to 2^-14
            flat[v] = np.clip((q + HALF) >> FRAC, 0, 255).astype(flat.dtype)
            newa = tot * ACC_ONE
            acc[v] = np.where(newa >= ACC_MAX * ONE, ACC_MAX, (newa + HALF) >> FRAC)
