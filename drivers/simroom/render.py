"""B-mode rendering of one imaging plane of the simulated patient (the simplest honest model).

Tissue is a stack of 2-D echo maps per plane, one every ``slice_mm`` along the plane's normal
(elevation): a low-frequency echogenicity map (anatomy: smooth texture, bright elliptic
structures and a capsule-like line) times fully developed speckle (complex Gaussian
scatterers filtered by an axial/lateral point-spread function, envelope-detected). The tissue
moves rigidly with the target's displacement; each frame samples the stack at the plane's
current offset from the tissue (in-plane shift by bilinear warp, elevation by blending the two
nearest slices: out-of-plane motion decorrelates the speckle), then applies per-frame noise
(NF1), depth attenuation with partial TGC, a brighter centre, and log compression to 8 bits.
Issue 3 replaces this with a point-scatterer phantom; the interface stays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PlaneGeometry:
    """A plane's image axes in the base frame at the robot's home pose."""

    width: int
    height: int
    spacing: tuple[float, float]
    u_dir: np.ndarray  # unit vector of image u in base
    v_dir: np.ndarray  # unit vector of image v in base
    normal: np.ndarray  # unit normal (elevation) in base


class PlaneRenderer:
    """Renders frames of one plane for a given tissue-to-plane offset."""

    MARGIN = 160  # px of tissue beyond the image on every side
    N_SLICES = 13
    SLICE_MM = 3.0  # speckle decorrelates over about one elevation beam width
    DYNAMIC_RANGE_DB = 50.0

    def __init__(self, geom: PlaneGeometry, seed: int, noise: float):
        self.g = geom
        self.noise = noise
        rng = np.random.default_rng(seed)
        H, W = geom.height + 2 * self.MARGIN, geom.width + 2 * self.MARGIN
        anatomy = self._anatomy(rng, H, W)
        self.slices = [anatomy * self._speckle(rng, H, W) for _ in range(self.N_SLICES)]
        self._ref = float(np.median(self.slices[0]))
        v = np.arange(geom.height, dtype=np.float32)[:, None] * geom.spacing[1]
        u = (np.arange(geom.width, dtype=np.float32)[None, :] - geom.width / 2) / geom.width
        # 0.5 dB/(cm MHz) at 3 MHz two-way, 70 % compensated by TGC; centre 20 % brighter
        atten_db = -0.3 * 0.5 * 3.0 * 2 * v / 10.0
        self._gain = (10 ** (atten_db / 20) * (1.0 + 0.2 * np.cos(np.pi * u))).astype(np.float32)
        self._noise_bank = rng.normal(1.0, 1.0, size=(4, geom.height + 64, geom.width + 64)).astype(np.float32)
        self._rng = rng

    @staticmethod
    def _anatomy(rng: np.random.Generator, H: int, W: int) -> np.ndarray:
        base = cv2.GaussianBlur(rng.normal(size=(H, W)).astype(np.float32), (0, 0), 10)
        base = (base - base.min()) / (np.ptp(base) + 1e-9)
        echo = 0.35 + 0.65 * base
        for _ in range(int(H * W / 9000)):
            c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
            axes = (int(rng.integers(4, 18)), int(rng.integers(3, 10)))
            cv2.ellipse(echo, c, axes, float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(1.2, 2.5)), -1)
        for _ in range(3):  # capsule-like bright curves
            pts = np.cumsum(rng.normal(0, 6, size=(40, 2)), axis=0) + [rng.uniform(0, W), rng.uniform(0, H)]
            cv2.polylines(echo, [pts.astype(np.int32)], False, 2.5, 2)
        return cv2.GaussianBlur(echo, (0, 0), 1.2)

    @staticmethod
    def _speckle(rng: np.random.Generator, H: int, W: int) -> np.ndarray:
        re = rng.normal(size=(H, W)).astype(np.float32)
        im = rng.normal(size=(H, W)).astype(np.float32)
        # PSF: axial (v) sigma 0.8 px with a carrier, lateral (u) sigma 1.8 px
        k_ax = cv2.getGaussianKernel(9, 0.8).astype(np.float32)
        k_lat = cv2.getGaussianKernel(13, 1.8).astype(np.float32)
        re = cv2.sepFilter2D(re, -1, k_lat, k_ax)
        im = cv2.sepFilter2D(im, -1, k_lat, k_ax)
        return cv2.magnitude(re, im)

    def render(self, du_px: float, dv_px: float, elev_mm: float) -> np.ndarray:
        """The frame for a tissue offset of (du, dv) px in-plane and elev_mm along the normal."""
        g = self.g
        k = elev_mm / self.SLICE_MM + (self.N_SLICES - 1) / 2
        k = float(np.clip(k, 0, self.N_SLICES - 1 - 1e-6))
        k0 = int(k)
        w = k - k0
        m = np.float32([[1, 0, du_px + self.MARGIN], [0, 1, dv_px + self.MARGIN]])
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        a = cv2.warpAffine(self.slices[k0], m, (g.width, g.height), flags=flags, borderMode=cv2.BORDER_REFLECT)
        if w > 1e-3:
            b = cv2.warpAffine(self.slices[k0 + 1], m, (g.width, g.height), flags=flags, borderMode=cv2.BORDER_REFLECT)
            a = cv2.addWeighted(a, 1 - w, b, w, 0)
        i, oy, ox = self._rng.integers(0, 4), self._rng.integers(0, 64), self._rng.integers(0, 64)
        n = self._noise_bank[i, oy : oy + g.height, ox : ox + g.width]
        env = a * self._gain * (1.0 + self.noise * (n - 1.0))
        env = np.maximum(env, 1e-6, out=env)
        db = 20.0 * np.log10(env / self._ref)
        out = (db + self.DYNAMIC_RANGE_DB * 0.5) * (255.0 / self.DYNAMIC_RANGE_DB)
        return np.clip(out, 0, 255).astype(np.uint8)
