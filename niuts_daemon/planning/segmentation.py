"""A lesion segmented over a volume: Livewire on the anchored slices, propagation between and
beyond them, contours in base coordinates (JSON) and a label volume.

The segmentation file (``niuts-segmentation`` version 1)::

    {"format": "niuts-segmentation", "version": 1, "frame": "base", "volume": "scan.nrrd",
     "slices": [{"index": 24, "z_mm": 200.0, "source": "anchors", "area_mm2": 182.1,
                 "contour_mm": [[x, y, z], ...]}, ...]}

Slices are planes of constant voxel index k (constant base z for a volume built in the base
frame), parallel to Tang's treatment plane. Anchors come as points in mm (base frame); each
anchored slice's points must lie on one slice.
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
    return Segmentation(vol, contours)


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
