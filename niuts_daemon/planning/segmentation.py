"""A lesion segmented over a volume: Livewire on the anchored slices, propagation between and
beyond them, contours in base coordinates (JSON) and a label volume.

The segmentation file (``niuts-segmentation`` version 1)::

    {"format": "niuts-segmentation", "version": 1, "frame": "base", "volume": "scan.nrrd",
     "slices": [{"index": 24, "z_mm": 200.0, "source": "anchors", "area_mm2": 182.1,
                 "contour_mm": [[x, y, z], ...]}, ...]}

Slices are planes of constant voxel index k (constant base z for a volume built in the base
frame), parallel to Tang's treatment plane. Anchors come as points in mm (base frame); each
anchored slice's points must lie on one slice.

Each slice's Livewire follows its own speckle, so a propagated contour wanders by a pixel or so
from one slice to the next where the lesion's surface does not. The propagated contours are
therefore regularised across slices (:func:`smooth_across_slices`): each contour as a radius per
ray about its centre, the radii and centres smoothed over neighbouring slices and rays. The
operator's anchored slices are kept as drawn (they weigh in on their neighbours), and a contour
that is not star-shaped about its centre (a ray crosses it more than once) is left as it is and
left out of its neighbours' smoothing: a radius function would fill its concavity.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from niuts_daemon.planning.livewire import LivewireParams, SliceContour, propagate, segment_slice
from niuts_daemon.volume.io import Volume

FORMAT = "niuts-segmentation"
VERSION = 1
WIGGLE_PX = 2.0  # a ray's crossings of one contour this close together are one edge, not a concavity


class SegmentationError(ValueError):
    """Anchors or a segmentation file that cannot be used, with the reason."""


@dataclass
class Segmentation:
    """Contours per slice (pixel coordinates of the slice) on a volume's grid."""

    volume: Volume
    contours: dict[int, SliceContour]

    def labels(self) -> np.ndarray:
        """(nz, ny, nx) uint8: 1 inside the lesion."""
        lab = np.zeros(self.volume.data.shape, np.uint8)
        for k, c in self.contours.items():
            lab[k] = c.mask(self.volume.data.shape[1:])
        return lab

    def contour_mm(self, k: int) -> np.ndarray:
        """(M, 3) base-frame points of slice k's contour."""
        c = self.contours[k]
        idx = np.c_[c.points_px.astype(float), np.full(len(c.points_px), float(k)), np.ones(len(c.points_px))]
        return (idx @ self.volume.index_to_world().T)[:, :3]

    def to_json(self, volume_name: str = "") -> dict:
        """The segmentation file's content."""
        vox_area = float(self.volume.spacing[0] * self.volume.spacing[1])
        slices = []
        for k in sorted(self.contours):
            c = self.contours[k]
            pts = self.contour_mm(k)
            slices.append(
                {
                    "index": int(k),
                    "z_mm": float(pts[0, 2]),
                    "source": c.source,
                    "area_mm2": round(float(c.mask(self.volume.data.shape[1:]).sum()) * vox_area, 3),
                    "contour_mm": [[round(float(v), 4) for v in p] for p in pts],
                }
            )
        return {"format": FORMAT, "version": VERSION, "frame": "base", "volume": volume_name, "slices": slices}


def anchors_to_slices(vol: Volume, groups: list[list[list[float]]]) -> dict[int, np.ndarray]:
    """Group anchor points (mm) into {slice index: (A, 2) pixel x, y}; each group must lie on one slice."""
    w2i = vol.world_to_index()
    out: dict[int, np.ndarray] = {}
    nz = vol.data.shape[0]
    for g, pts in enumerate(groups):
        p = np.asarray(pts, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
            raise SegmentationError(f"anchor group {g}: need at least 3 points [x, y, z] in mm, got shape {p.shape}")
        idx = (np.c_[p, np.ones(len(p))] @ w2i.T)[:, :3]
        ks = np.rint(idx[:, 2]).astype(int)
        if len(set(ks.tolist())) != 1:
            raise SegmentationError(f"anchor group {g}: points lie on slices {sorted(set(ks.tolist()))}, not one slice")
        k = int(ks[0])
        if not 0 <= k < nz:
            raise SegmentationError(f"anchor group {g}: slice {k} is outside the volume (0..{nz - 1})")
        out[k] = idx[:, :2]
    return out


def segment(
    vol: Volume, anchored: dict[int, np.ndarray], p: LivewireParams | None = None, propagate_slices: bool = True
) -> Segmentation:
    """Livewire on the anchored slices; then fill the slices between and beyond them by propagation."""
    p = p or LivewireParams()
    if not anchored:
        raise SegmentationError("no anchored slice: give at least one slice's anchors")
    contours = {k: segment_slice(vol.data[k], k, a, p) for k, a in sorted(anchored.items())}
    if propagate_slices:
        keys = sorted(contours)
        extra: dict[int, SliceContour] = {}
        for i, k in enumerate(keys):
            lo = keys[i - 1] if i > 0 else None
            hi = keys[i + 1] if i + 1 < len(keys) else None
            # between two anchored slices each side fills half the gap; outside them, until the lesion ends
            down = propagate(vol.data, contours[k], -1, p, None if lo is None else (k - lo - 1) // 2)
            up = propagate(vol.data, contours[k], +1, p, None if hi is None else (hi - k) // 2)
            for c in down + up:
                extra.setdefault(c.index, c)
        for k, c in extra.items():
            contours.setdefault(k, c)
        contours = smooth_across_slices(contours, p)
    return Segmentation(vol, contours)


def _without_spurs(points: np.ndarray) -> np.ndarray:
    """The closed path without repeated points and without the spurs where it runs out and back
    along the same pixels (Livewire does, where a segment joins an anchor from its far side)."""
    pts = [tuple(q) for q in np.asarray(points).tolist()]
    for _ in range(2):  # the second pass takes a spur that straddles the path's start
        out: list[tuple] = []
        for q in pts:
            if out and q == out[-1]:
                continue
            if len(out) >= 2 and q == out[-2]:
                out.pop()
                continue
            out.append(q)
        while len(out) > 2 and out[-1] == out[0]:
            out.pop()
        pts = out[len(out) // 2 :] + out[: len(out) // 2]
    return np.asarray(pts, dtype=float)


def _radii(points: np.ndarray, center: np.ndarray, n_rays: int) -> np.ndarray | None:
    """The contour's distance from ``center`` along ``n_rays`` rays, or None where a ray meets
    it more than once or not at all (the contour is not star-shaped about ``center``)."""
    a = _without_spurs(points) - center
    if len(a) < 3:
        return None
    b = np.roll(a, -1, axis=0)
    th = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    d = np.stack([np.cos(th), np.sin(th)], axis=1)  # (R, 2)
    # which side of each ray's line each vertex lies on; an edge crosses the line where its two
    # ends differ (half-open: a ray through a vertex counts it once)
    ca = d[:, None, 0] * a[None, :, 1] - d[:, None, 1] * a[None, :, 0]  # (R, M)
    cb = d[:, None, 0] * b[None, :, 1] - d[:, None, 1] * b[None, :, 0]
    crosses = (ca >= 0) != (cb >= 0)
    t = ca / np.where(crosses, ca - cb, 1.0)  # where along the edge the line is crossed
    q = a[None, :, :] + t[..., None] * (b - a)[None, :, :]
    s = (q * d[:, None, :]).sum(axis=-1)  # how far along the ray
    hit = crosses & (s > 1e-9)
    n = hit.sum(axis=1)
    far = np.where(hit, s, -np.inf).max(axis=1)
    near = np.where(hit, s, np.inf).min(axis=1)
    # a ray may cross a pixel's zig-zag where a path joins an anchor three times: that is a
    # wiggle, not a concavity, when its crossings lie within ``WIGGLE_PX`` of each other
    if not np.all((n % 2 == 1) & (far - near <= WIGGLE_PX)):
        return None
    return far


def _gauss(values: np.ndarray, sigma: float, axis: int, wrap: bool) -> np.ndarray:
    if sigma <= 0:
        return values
    n = int(np.ceil(3 * sigma))
    w = np.exp(-0.5 * (np.arange(-n, n + 1) / sigma) ** 2)
    v = np.moveaxis(values, axis, 0)
    idx = np.arange(-n, len(v) + n)
    idx = idx % len(v) if wrap else np.clip(idx, 0, len(v) - 1)  # rays go round; slices end at the last
    padded = v[idx]
    out = sum(w[i] * padded[i : i + len(v)] for i in range(2 * n + 1)) / w.sum()
    return np.moveaxis(out, 0, axis)


def smooth_across_slices(contours: dict[int, SliceContour], p: LivewireParams) -> dict[int, SliceContour]:
    """Regularise the propagated contours over neighbouring slices (see the module docstring):
    radii and centres smoothed with Gaussians of ``p.smooth_slices`` slices and ``p.smooth_rays``
    rays, over each run of consecutive star-shaped slices; anchored slices are kept as drawn."""
    if p.smooth_slices <= 0 and p.smooth_rays <= 0:
        return contours
    out = dict(contours)
    radial: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for k, c in contours.items():
        center = c.points_px.astype(float).mean(axis=0)
        r = _radii(c.points_px, center, p.n_rays)
        if r is not None:
            radial[k] = (center, r)
    runs: list[list[int]] = []
    for k in sorted(radial):
        if runs and k == runs[-1][-1] + 1:
            runs[-1].append(k)
        else:
            runs.append([k])
    th = np.linspace(0.0, 2 * np.pi, p.n_rays, endpoint=False)
    d = np.stack([np.cos(th), np.sin(th)], axis=1)
    for run in runs:
        centers = np.array([radial[k][0] for k in run])
        radii = np.array([radial[k][1] for k in run])
        centers = _gauss(centers, p.smooth_slices, 0, wrap=False)
        radii = _gauss(_gauss(radii, p.smooth_slices, 0, wrap=False), p.smooth_rays, 1, wrap=True)
        for i, k in enumerate(run):
            c = contours[k]
            if c.source == "anchors":
                continue
            out[k] = SliceContour(k, centers[i] + radii[i][:, None] * d, c.anchors_px, c.source)
    return out


def write_segmentation(path: str | Path, seg: Segmentation, volume_name: str = "") -> None:
    """Write the segmentation JSON."""
    Path(path).write_text(json.dumps(seg.to_json(volume_name), indent=1))


def read_contours(path: str | Path) -> dict[int, np.ndarray]:
    """{slice index: (M, 3) contour in mm} from a segmentation file; SegmentationError naming the problem."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SegmentationError(f"{path}: cannot read a segmentation: {exc}") from None
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise SegmentationError(f"{path}: not a {FORMAT} version {VERSION} file")
    out = {}
    for s in doc.get("slices", []):
        pts = np.asarray(s.get("contour_mm", []), dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
            raise SegmentationError(f"{path}: slice {s.get('index')} has no usable contour_mm")
        out[int(s["index"])] = pts
    if not out:
        raise SegmentationError(f"{path}: no slices")
    return out
