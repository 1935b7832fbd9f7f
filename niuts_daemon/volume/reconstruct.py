"""3-D reconstruction from tracked frames, as PLUS's VolumeReconstructor runs it.

1. For every frame with a valid ``ImageToReference`` (found through the device set's fixed
   transforms and the frame's own, e.g. ImageToProbe, ProbeToTracker, ReferenceToTracker), the
   four corners of its clip rectangle are mapped to the reference frame; the volume's origin is
   their minimum and it has ``round((max - min) / spacing) + 1`` voxels along each axis, unless
   the device set fixes OutputOrigin and OutputExtent. (PLUS's current source takes the ceiling;
   the PLUS that made the reference volumes in PlusLibData rounded, and all six of their sizes
   agree with rounding and three disagree with the ceiling, so we round.)
2. Every ``SkipInterval``-th frame is pasted (:mod:`niuts_daemon.volume.paste`) through
   ``VolumeIndexFromReference . ImageToReference`` (frame pixels are 1 unit: the ImageToProbe
   calibration carries the pixel size, as in PLUS).
3. With FillHoles ON, empty voxels take the mean of the filled voxels in a growing cube around
   them (3, 5, 7 voxels wide). PLUS's hole filler has configurable kernels (``HoleFilling``);
   ours is this fixed scheme, documented as such.

Frames are given in MF orientation with their per-frame transforms; see
:func:`frames_from_sequence` for PLUS sequence files.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from niuts_daemon.errors import FrameError
from niuts_daemon.volume.paste import Grid, paste_frame, pixel_mask
from niuts_daemon.volume.plusconfig import ReconParams, TransformGraph, split_transform_name


@dataclass(frozen=True)
class TrackedFrame:
    """One frame (H, W uint8, MF) with its per-frame transforms (valid ones only)."""

    image: np.ndarray
    transforms: dict[tuple[str, str], np.ndarray]


@dataclass
class ReconResult:
    """The reconstructed grid and how many frames went in."""

    grid: Grid
    frames_used: int
    frames_total: int


def frames_from_sequence(seq) -> list[TrackedFrame]:
    """Tracked frames from a :class:`drivers.imaging.plus.Sequence` (transforms whose status is OK)."""
    names = sorted(
        {k for ff in seq.frame_fields for k in ff if k.endswith("Transform") and split_transform_name(k[:-9])}
    )
    mats = {n: seq.transform(n) for n in names}
    out = []
    for i in range(len(seq)):
        tf = {}
        for n, (m, ok) in mats.items():
            if ok[i] and np.all(np.isfinite(m[i])):
                pair = split_transform_name(n[: -len("Transform")])
                assert pair is not None
                tf[pair] = m[i]
        out.append(TrackedFrame(seq.frames[i], tf))
    return out


def image_to_reference(frames: Sequence[TrackedFrame], graph: TransformGraph, params: ReconParams) -> list:
    """Each frame's ImageToReference matrix, or None where the chain is broken or invalid."""
    return [graph.find(params.image_frame, params.reference_frame, f.transforms) for f in frames]


def fit_extent(
    frames: Sequence[TrackedFrame], mats: Sequence[np.ndarray | None], params: ReconParams
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """(origin mm, voxel counts x, y, z) covering every valid frame's clip rectangle, as PLUS fits it."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for f, m in zip(frames, mats, strict=True):
        if m is None:
            continue
        h, w = f.image.shape
        x0, x1, y0, y1 = 0.0, float(w - 1), 0.0, float(h - 1)
        if params.clip_size[0] > 0 and params.clip_size[1] > 0:
            x0 = max(x0, params.clip_origin[0])
            x1 = min(x1, params.clip_origin[0] + params.clip_size[0])
            y0 = max(y0, params.clip_origin[1])
            y1 = min(y1, params.clip_origin[1] + params.clip_size[1])
        corners = np.array([[x0, y0, 0, 1], [x0, y1, 0, 1], [x1, y0, 0, 1], [x1, y1, 0, 1]], dtype=float)
        ref = (m @ corners.T).T[:, :3]
        lo = np.minimum(lo, ref.min(axis=0))
        hi = np.maximum(hi, ref.max(axis=0))
    if not np.all(np.isfinite(lo)):
        raise FrameError(
            "sequence",
            f"no frame has a valid {params.image_frame}To{params.reference_frame} transform: nothing to reconstruct",
        )
    sp = np.asarray(params.spacing, dtype=float)
    n = tuple(int(math.floor((hi[i] - lo[i]) / sp[i] + 0.5)) + 1 for i in range(3))
    return lo, n  # type: ignore[return-value]


def reconstruct(
    frames: Sequence[TrackedFrame], params: ReconParams, fixed: dict[tuple[str, str], np.ndarray]
) -> ReconResult:
    """Reconstruct a volume from tracked frames with the device set's parameters and fixed transforms."""
    graph = TransformGraph(fixed)
    mats = image_to_reference(frames, graph, params)
    if params.origin is not None and params.extent is not None:
        origin = np.asarray(params.origin, dtype=float)
        e = params.extent
        n = (e[1] - e[0] + 1, e[3] - e[2] + 1, e[5] - e[4] + 1)
        origin = origin + np.asarray([e[0], e[2], e[4]]) * np.asarray(params.spacing)
    else:
        origin, n = fit_extent(frames, mats, params)
    sp = np.asarray(params.spacing, dtype=float)
    grid = Grid(
        data=np.zeros((n[2], n[1], n[0]), dtype=np.uint8),
        acc=np.zeros((n[2], n[1], n[0]), dtype=np.uint16),
        origin=origin,
        spacing=sp,
    )
    vox_from_ref = np.diag([1 / sp[0], 1 / sp[1], 1 / sp[2], 1.0])
    vox_from_ref[:3, 3] = -origin / sp
    masks: dict[tuple[int, int], np.ndarray] = {}
    used = 0
    for i in range(0, len(frames), params.skip_interval):
        m = mats[i]
        if m is None:
            continue
        img = frames[i].image
        if img.shape not in masks:
            masks[img.shape] = pixel_mask(params, *img.shape)
        paste_frame(grid, img, vox_from_ref @ m, masks[img.shape], params)
        used += 1
    if params.fill_holes:
        fill_holes(grid)
    return ReconResult(grid, used, len(frames))


def fill_holes(grid: Grid, widths: Iterable[int] = (3, 5, 7)) -> int:
    """Fill empty voxels (accumulation 0) inside the scanned region with the mean of filled
    neighbours in a cube of growing width; return how many were filled."""
    filled = grid.acc > 0
    data = grid.data.astype(np.float64)
    total = 0
    for wdt in widths:
        r = wdt // 2
        s = _box_sum(np.where(filled, data, 0.0), r)
        c = _box_sum(filled.astype(np.float64), r)
        hole = ~filled & (c > 0)
        if not hole.any():
            break
        data[hole] = s[hole] / c[hole]
        filled = filled | hole
        total += int(hole.sum())
    grid.data[...] = np.clip(np.rint(data), 0, 255).astype(np.uint8)
    grid.acc[(grid.acc == 0) & filled] = 1
    return total


def _box_sum(a: np.ndarray, r: int) -> np.ndarray:
    """Sum over a (2r+1)^3 cube around every voxel (zero outside), by cumulative sums."""
    out = a
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (r + 1, r)
        c = np.cumsum(np.pad(out, pad), axis=axis)
        n = out.shape[axis]
        hi = np.take(c, np.arange(2 * r + 1, 2 * r + 1 + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        out = hi - lo
    return out
