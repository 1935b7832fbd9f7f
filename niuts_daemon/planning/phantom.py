"""Simulated breast volumes with a lesion of known shape, for testing segmentation and planning.

The tissue is B-mode-like speckle (Rayleigh amplitude, smoothed to a speckle size of about a
millimetre) at a mean grey of ``tissue``; the lesion, a hypoechoic ellipsoid as most breast
carcinomas are, has the mean grey ``lesion``. The ellipsoid's centre, semi-axes and an optional
rotation about z are known exactly, so a test can take anchor points on the true boundary and
measure Dice against the true mask.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from niuts_daemon.volume.io import Volume


@dataclass(frozen=True)
class Ellipsoid:
    """A lesion: centre (mm, base frame), semi-axes (mm) and a rotation about z (deg)."""

    center: tuple[float, float, float]
    semi_axes: tuple[float, float, float]
    yaw_deg: float = 0.0

    def inside(self, pts: np.ndarray) -> np.ndarray:
        """Booleans: which points (..., 3) in mm lie inside."""
        d = np.asarray(pts, dtype=float) - np.asarray(self.center)
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        u = c * d[..., 0] + s * d[..., 1]
        v = -s * d[..., 0] + c * d[..., 1]
        a, b, e = self.semi_axes
        return (u / a) ** 2 + (v / b) ** 2 + (d[..., 2] / e) ** 2 <= 1.0

    def section(self, z: float) -> tuple[float, float] | None:
        """Semi-axes (mm) of the ellipse cut at height z, or None if the plane misses the lesion."""
        t = 1.0 - ((z - self.center[2]) / self.semi_axes[2]) ** 2
        if t <= 0:
            return None
        return self.semi_axes[0] * math.sqrt(t), self.semi_axes[1] * math.sqrt(t)

    def boundary_points(self, z: float, n: int = 4, phase_deg: float = 0.0) -> np.ndarray:
        """n points (mm) on the true boundary of the section at height z, evenly spaced in angle."""
        sec = self.section(z)
        if sec is None:
            raise ValueError(f"the plane z = {z} mm misses the lesion")
        a, b = sec
        t = np.radians(phase_deg + np.arange(n) * 360.0 / n)
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        u, v = a * np.cos(t), b * np.sin(t)
        return np.stack([self.center[0] + c * u - s * v, self.center[1] + s * u + c * v, np.full(n, z)], axis=1)


def voxel_centers(vol: Volume) -> np.ndarray:
    """(nz, ny, nx, 3) mm positions of every voxel."""
    nz, ny, nx = vol.data.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    idx = np.stack([i, j, k, np.ones_like(i)], axis=-1).astype(float)
    return (idx @ vol.index_to_world().T)[..., :3]


def breast_volume(
    lesion: Ellipsoid,
    shape_xyz: tuple[int, int, int] = (80, 80, 48),
    spacing_mm: float = 0.5,
    origin_mm: tuple[float, float, float] = (-20.0, -20.0, 188.0),
    tissue: float = 130.0,
    lesion_grey: float = 45.0,
    seed: int = 0,
) -> tuple[Volume, np.ndarray]:
    """(volume, true lesion mask (nz, ny, nx)) of speckled tissue around a hypoechoic lesion."""
    rng = np.random.default_rng(seed)
    nx, ny, nz = shape_xyz
    vol = Volume(np.zeros((nz, ny, nx), np.uint8), np.asarray(origin_mm, float), np.full(3, spacing_mm))
    truth = lesion.inside(voxel_centers(vol))
    mean = np.where(truth, lesion_grey, tissue)
    speckle = rng.rayleigh(1.0, size=(nz, ny, nx)) / math.sqrt(math.pi / 2)  # unit mean
    for k in range(nz):
        speckle[k] = cv2.GaussianBlur(speckle[k].astype(np.float32), (0, 0), 1.0)
    vol.data[...] = np.clip(mean * speckle, 0, 255).astype(np.uint8)
    return vol, truth


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice coefficient 2|A and B| / (|A| + |B|) of two masks (1.0 for two empty masks)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    s = a.sum() + b.sum()
    return 1.0 if s == 0 else float(2.0 * np.logical_and(a, b).sum() / s)


@dataclass(frozen=True)
class LinearScan:
    """A simulated robot scan: B-mode frames (N, H, W uint8, MF) and each frame's ProbeToBase pose,
    with the probe calibration ImageToProbe (pixels to mm)."""

    frames: np.ndarray
    probe_to_base: np.ndarray  # (N, 4, 4)
    image_to_probe: np.ndarray  # (4, 4)
    timestamps: np.ndarray


def linear_scan(
    lesion: Ellipsoid,
    y_range_mm: tuple[float, float],
    step_mm: float = 0.5,
    x0_mm: float = 0.0,
    face_z_mm: float = 280.0,
    size_px: tuple[int, int] = (160, 120),
    pixel_mm: float = 0.25,
    speed_mm_s: float = 5.0,
    tissue: float = 130.0,
    lesion_grey: float = 45.0,
    seed: int = 0,
) -> LinearScan:
    """Frames of a linear scan along base y, the imaging plane x-z looking up (+z) from face_z_mm,
    as Tang's robot scans (section 3.4, Fig. 9): lateral pixels along +x from x0_mm, depth pixels
    along +z."""
    rng = np.random.default_rng(seed)
    w, h = size_px
    i2p = np.array(
        [[pixel_mm, 0, 0, 0], [0, 0, -pixel_mm, 0], [0, pixel_mm, 0, 0], [0, 0, 0, 1]], dtype=float
    )  # image u -> probe x, image v (depth) -> probe z, image normal -> probe -y (right-handed)
    ys = np.arange(y_range_mm[0], y_range_mm[1] + 1e-9, step_mm)
    u, v = np.meshgrid(np.arange(w), np.arange(h), indexing="xy")
    frames = np.zeros((len(ys), h, w), np.uint8)
    poses = np.zeros((len(ys), 4, 4))
    for n, y in enumerate(ys):
        p2b = np.eye(4)
        p2b[:3, 3] = (x0_mm, y, face_z_mm)
        poses[n] = p2b
        pix = np.stack([u, v, np.zeros_like(u), np.ones_like(u)], axis=-1).astype(float)
        pts = (pix @ (p2b @ i2p).T)[..., :3]
        mean = np.where(lesion.inside(pts), lesion_grey, tissue)
        raw = rng.rayleigh(1.0, size=(h, w)) / math.sqrt(math.pi / 2)
        speckle = cv2.GaussianBlur(raw.astype(np.float32), (0, 0), 1.0)
        frames[n] = np.clip(mean * speckle, 0, 255).astype(np.uint8)
    return LinearScan(frames, poses, i2p, ys / speed_mm_s)


def device_set_xml(scan: LinearScan, spacing_mm: float = 0.5, interpolation: str = "LINEAR") -> str:
    """A PLUS device set reconstructing the scan in the base frame (Reference = robot base)."""
    m = " ".join(f"{v:.9g}" for v in scan.image_to_probe.reshape(-1))
    return (
        '<PlusConfiguration version="2.1">\n  <CoordinateDefinitions>\n'
        f'    <Transform From="Image" To="Probe" Matrix="{m}" />\n  </CoordinateDefinitions>\n'
        f'  <VolumeReconstruction OutputSpacing="{spacing_mm} {spacing_mm} {spacing_mm}" '
        f'Interpolation="{interpolation}" CompoundingMode="MEAN" FillHoles="ON" />\n</PlusConfiguration>\n'
    )
