"""B-mode frames from precomputed speckle fields warped by the motion: the room's cheap renderer.

The scatterer renderer (:class:`~simroom.scanner.PlaneScanner`) splats a million scatterers per
frame and plane (about 9 ms on one of this machine's cores). The image model does not need that: the
echo of a tissue point depends only on the tissue around it, which moves rigidly over the
point-spread function's few tenths of a millimetre. So the complex echo (after the
point-spread function, before the envelope) is computed once, in **tissue coordinates**, on
a grid aligned with the plane's home pose: a stack of layers, each what the plane would see
at home shifted by ``k * ELEV_STEP_MM`` along its normal, grown on every side by how far the
breathing and the robot can carry tissue (the ``reach``). The layers come from the same
scatterers, beam profile and point-spread function as the scatterer renderer, so the speckle,
the echogenicities of every tissue, the stone's bright echo and the elevation beam are the
same.

Per frame, every pixel's base-frame position ``x`` is mapped back to the tissue point that is
there now, ``p`` with ``p + f(p) d = x`` (the phantom's own motion model, so the ground truth
``p + f(p) d`` is what the image shows), on a coarse grid (the map is smooth: affine plus the
slowly varying motion weight) that a bilinear upscaling brings to every pixel. Two remaps of the
layer atlas (the two layers around the point's elevation) blended in the complex domain give
the echo; what follows is the scatterer renderer's own :meth:`~simroom.scanner.PlaneScanner.finish`
(shadows NF2 and contact loss NF6 as transmission, thermal noise NF1, envelope, depth gain,
blur NF5, log compression). NF4's bubbles go through the point-spread function as before. NF3
(texture change: out-of-plane decorrelation) moves each region of the image a little along
the elevation, by a smooth random phase per region, so the speckle decorrelates as it does
with out-of-plane motion while the anatomy stays.

Cost: the layers take a few seconds of a core to build (166 layers for the default planes and
breathing; :func:`simroom.room.render_worker` builds them all before the room reports ready, so
that no frame waits for one; used directly, a frame that needs a missing layer builds it); a
frame is then two remaps and some array operations, about half the scatterer renderer's time
(``bench/frames.py`` measures both side by side). Memory: 8 bytes per pixel of
the grown tile per layer (about 290 MB for the two default planes).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from niuts_daemon.config import NoiseConfig
from simroom.phantom import Phantom
from simroom.scanner import WAVELENGTH_MM, PlaneScanner

NO_NOISE = NoiseConfig(nf1=0.0, nf2=0.0, nf3=0.0, nf4=0.0, nf5=0.0, nf6=0.0)
_MAX_ATLAS_PX = 32000  # cv2.remap works in 16-bit fixed point: source coordinates below 32767


def _translation(p: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = p
    return m


class _Projected(NamedTuple):
    """A plane's scatterers on its grown tile, sorted by elevation: per scatterer its elevation
    from the middle layer (mm), 1 / the beam's elevation sigma at its depth, and its four
    bilinear pixel indices with the complex amplitude's share of each (real, imaginary)."""

    e: np.ndarray
    inv_se: np.ndarray
    idx: np.ndarray
    re: np.ndarray
    im: np.ndarray


class SpeckleFieldScanner(PlaneScanner):
    """Renders one imaging plane by warping the precomputed tissue echo with the motion.

    ``reach_mm``: how far (mm) tissue seen by the plane can lie from the home image along the
    home pose's u, v and normal axes, from the breathing and the robot's following; tissue
    beyond it is shown at the edge of the precomputed field.
    """

    ELEV_STEP_MM = 0.5  # layer spacing: neighbouring layers correlate 0.95 at the 1.1 mm beam waist
    COARSE_PX = 8  # the motion map's grid: f varies over millimetres, 8 px = 2.4 mm
    NF3_ELEV_MM = 2.5  # NF3 = 1: regions drift up to this far along the elevation
    NF3_HZ = 0.35  # as the scatterer renderer's texture change

    def __init__(
        self,
        phantom: Phantom,
        width: int,
        height: int,
        spacing: tuple[float, float],
        image_to_base_home: np.ndarray,
        reach_mm: tuple[float, float, float],
        seed: int = 0,
    ):
        super().__init__(phantom, width, height, spacing, image_to_base_home, seed)
        home = np.asarray(image_to_base_home, dtype=float)
        if any(r < 0 or not math.isfinite(r) for r in reach_mm):
            raise ValueError(f"reach_mm must be finite and >= 0, got {reach_mm}")
        self.rot0 = home[:3, :3].copy()
        self.org0 = home[:3, 3].copy()
        self.mu = int(math.ceil(reach_mm[0] / self.su)) + 2
        self.mv = int(math.ceil(reach_mm[1] / self.sv)) + 2
        self.kc = int(math.ceil((reach_mm[2] + self.NF3_ELEV_MM) / self.ELEV_STEP_MM)) + 1
        self.n_layers = 2 * self.kc + 1
        self.tile_w, self.tile_h = width + 2 * self.mu, height + 2 * self.mv
        # the atlas: rows of tiles, each row's last tile repeating the next row's first, so that
        # layer k + 1 is always the tile right of layer k's: one lookup per pixel, not two
        self.per_row = max(1, min(self.n_layers - 1, _MAX_ATLAS_PX // self.tile_w - 1))
        rows = (self.n_layers - 2) // self.per_row + 1
        if rows * self.tile_h > _MAX_ATLAS_PX:
            raise ValueError(
                f"reach_mm {reach_mm} needs {self.n_layers} layers of {self.tile_w}x{self.tile_h} px: "
                f"more than one {_MAX_ATLAS_PX}-px atlas holds"
            )
        self.atlas = np.zeros((rows * self.tile_h, (self.per_row + 1) * self.tile_w, 2), np.float32)
        ks = np.arange(self.n_layers)
        self.tile_x = ((ks % self.per_row) * self.tile_w).astype(np.float32)
        self.tile_y = ((ks // self.per_row) * self.tile_h).astype(np.float32)
        self.home = home
        self.built = np.zeros(self.n_layers, bool)
        self._proj: _Projected | None = None
        # the coarse grid as cv2.resize's bilinear upscaling by COARSE_PX sees it (pixel centres:
        # grid point j at x = S (j - 1) + (S - 1) / 2), one point beyond the image on every side,
        # so that cropping the upscaled grid by S leaves only interpolated, never clamped, pixels
        s_px = self.COARSE_PX
        self.coarse_shape = (math.ceil(height / s_px + 1.5), math.ceil(width / s_px + 1.5))
        cu = s_px * (np.arange(self.coarse_shape[1]) - 1) + (s_px - 1) / 2
        cv = s_px * (np.arange(self.coarse_shape[0]) - 1) + (s_px - 1) / 2
        self.cu, self.cv = np.meshgrid(cu * self.su, cv * self.sv)
        # NF3: a smooth random phase per region (a few per image side)
        phase = np.random.default_rng(seed + 7919).uniform(0, 2 * np.pi, (4, 5)).astype(np.float32)
        self.nf3_phase = cv2.resize(phase, self.coarse_shape[::-1], interpolation=cv2.INTER_CUBIC)

    def _projected(self) -> _Projected:
        """The scatterers that any layer sees, projected once onto the grown tile (the layers are
        the same tile shifted along the normal: only the elevation weight differs between them)."""
        if self._proj is not None:
            return self._proj
        shift = _translation(-self.mu * self.su * self.rot0[:, 0] - self.mv * self.sv * self.rot0[:, 1])
        pose = (shift @ self.home).astype(np.float32)
        o, uh, vh, nh = pose[:3, 3], pose[:3, 0], pose[:3, 1], pose[:3, 2]
        h, w = self.tile_h, self.tile_w
        u = self.pos @ (uh / np.float32(self.su)) - np.float32(o @ uh / self.su)
        v = self.pos @ (vh / np.float32(self.sv)) - np.float32(o @ vh / self.sv)
        e = self.pos @ nh - np.float32(o @ nh)  # elevation from the middle layer, mm
        reach = self.kc * self.ELEV_STEP_MM + self.SLAB_MM
        keep = np.flatnonzero((u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1) & (np.abs(e) <= reach))
        keep = keep[np.argsort(e[keep], kind="stable")]  # each layer's slab: one contiguous slice
        u, v, e = u[keep], v[keep], e[keep]
        depth = (v - np.float32(self.mv)) * np.float32(self.sv)
        se = self.ELEV_SIGMA0_MM * np.sqrt(1 + ((depth - self.ELEV_FOCUS_MM) / self.ELEV_RAYLEIGH_MM) ** 2)
        phase = self.phase0[keep] + np.float32(4 * np.pi / WAVELENGTH_MM) * depth
        amp = self.amp[keep]
        iu, iv = u.astype(np.int32), v.astype(np.int32)
        fu, fv = u - iu, v - iv
        wt = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
        base = iv * w + iu
        idx = np.stack([base, base + 1, base + w, base + w + 1], axis=1)
        self._proj = _Projected(
            e,
            (1.0 / se).astype(np.float32),
            idx,
            (amp * np.cos(phase))[:, None] * wt,
            (amp * np.sin(phase))[:, None] * wt,
        )
        return self._proj

    def build_layer(self, k: int) -> None:
        """Layer ``k``: the complex echo after the point-spread function, at home shifted along
        the normal by ``(k - kc) * ELEV_STEP_MM``, on the grown tile (its row ``mv`` is the image's top):
        what :meth:`~simroom.scanner.PlaneScanner.scatter_echo` forms for that pose, from the
        scatterers projected once (:meth:`_projected`; 2x faster than a projection per layer)."""
        if self.built[k]:
            return
        pr = self._projected()
        z = np.float32((k - self.kc) * self.ELEV_STEP_MM)
        # the keys in the array's own dtype: mixed dtypes make searchsorted copy the whole array
        a, b = np.searchsorted(pr.e, np.array([z - self.SLAB_MM, z + self.SLAB_MM], np.float32))
        g = np.exp(np.float32(-0.5) * ((pr.e[a:b] - z) * pr.inv_se[a:b]) ** 2)[:, None]
        n = self.tile_w * self.tile_h
        idx = pr.idx[a:b].ravel()
        re = np.bincount(idx, weights=(pr.re[a:b] * g).ravel(), minlength=n)[:n].astype(np.float32)
        im = np.bincount(idx, weights=(pr.im[a:b] * g).ravel(), minlength=n)[:n].astype(np.float32)
        shape = (self.tile_h, self.tile_w)
        row, col = divmod(k, self.per_row)
        slots = [(row, col)] if row * self.tile_h < self.atlas.shape[0] else []
        if col == 0 and row > 0:  # also the last tile of the row above
            slots.append((row - 1, self.per_row))
        field = np.dstack([self._psf(re.reshape(shape)), self._psf(im.reshape(shape))])
        for r, c in slots:
            y, x = r * self.tile_h, c * self.tile_w
            self.atlas[y : y + self.tile_h, x : x + self.tile_w] = field
        self.built[k] = True
        if self.built.all():  # the scatterers served only the layers: free this plane's copies (~100 MB)
            self._proj = None
            self.pos, self.f, self.amp = self.pos[:0], self.f[:0], self.amp[:0]
            self.phase0, self.n_sorted = self.phase0[:0], self.n_sorted[:0]

    def build_next(self) -> bool:
        """Build the missing layer nearest the home plane; False when every layer is built.

        One step of :meth:`build_all`, for callers that spread the building over their own time
        (a frame that needs a missing layer builds it itself: a stall the room cannot afford)."""
        missing = np.flatnonzero(~self.built)
        if len(missing) == 0:
            return False
        self.build_layer(int(missing[np.argmin(np.abs(missing - self.kc))]))
        return True

    def build_all(self) -> None:
        """Build every layer now (the room's render worker before it reports ready, benchmarks)."""
        while self.build_next():
            pass

    def tissue_map(self, image_to_base: np.ndarray, d: np.ndarray, t: float, nl: NoiseConfig) -> np.ndarray:
        """Per coarse-grid point (rows, cols, 3): the tissue seen there now, as (column, row, layer)
        of the precomputed field; grid point (j, i) is at image pixel (S (i - 1) + (S - 1) / 2,
        S (j - 1) + (S - 1) / 2), S = ``COARSE_PX``."""
        x = (
            image_to_base[:3, 3][None, None, :]
            + self.cu[..., None] * image_to_base[:3, 0]
            + self.cv[..., None] * image_to_base[:3, 1]
        ).reshape(-1, 3)
        d64 = np.asarray(d, dtype=float)
        # p = x - s d with s = f(p): one scalar equation per point, h(s) = s - f(x - s d) = 0, whose
        # slope 1 + grad f . d stays in (0.3, 2): the plain iteration s <- f(x - s d) converges
        # only as (grad f . d)^n (0.6 per step across the abdominal wall at deep inhale), secant
        # steps superlinearly: five evaluations of f leave < 1e-4 mm
        f = self.ph.motion_weight
        s_prev = f(x)
        s = f(x - s_prev[:, None] * d64)
        h_prev = s_prev - s
        for _ in range(3):
            h = s - f(x - s[:, None] * d64)
            denom = h - h_prev
            ok = np.abs(denom) > 1e-15
            step = np.where(ok, h * (s - s_prev) / np.where(ok, denom, 1.0), 0.0)
            s_prev, h_prev = s, h
            s = s - step
        p = x - s[:, None] * d64
        q = (p - self.org0) @ self.rot0  # tissue in the home image's (u, v, n), mm
        m = np.empty((len(q), 3), np.float32)
        m[:, 0] = q[:, 0] / self.su + self.mu
        m[:, 1] = q[:, 1] / self.sv + self.mv
        m[:, 2] = q[:, 2] / self.ELEV_STEP_MM + self.kc
        m = m.reshape(*self.cu.shape, 3)
        if nl.nf3 > 0:
            amp = nl.nf3 * self.NF3_ELEV_MM / self.ELEV_STEP_MM
            m[..., 2] += np.float32(amp) * np.sin(np.float32(2 * np.pi * self.NF3_HZ * t) + self.nf3_phase)
        np.clip(m[..., 0], 0, self.tile_w - 1.001, out=m[..., 0])
        np.clip(m[..., 1], 0, self.tile_h - 1.001, out=m[..., 1])
        np.clip(m[..., 2], 0, self.n_layers - 1.001, out=m[..., 2])  # the floor is at most the last but one
        return m

    def _upscale(self, coarse: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s_px = self.COARSE_PX
        full = cv2.resize(coarse, (coarse.shape[1] * s_px, coarse.shape[0] * s_px), interpolation=cv2.INTER_LINEAR)
        full = full[s_px : s_px + self.H, s_px : s_px + self.W]  # views: cv2.split costs 10 ms here
        return full[..., 0], full[..., 1], full[..., 2]

    def pixel_map(
        self, image_to_base: np.ndarray, d: np.ndarray, t: float, nl: NoiseConfig
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pixel (rows, cols each): the precomputed field's column, row and layer that the
        pixel shows for this pose and displacement (what :meth:`render` samples)."""
        return self._upscale(self.tissue_map(image_to_base, d, t, nl))

    def field_coordinates(self, p_material: np.ndarray) -> np.ndarray:
        """(column, row, layer) of the precomputed field at material points (N x 3, mm)."""
        q = (np.atleast_2d(np.asarray(p_material, dtype=float)) - self.org0) @ self.rot0
        return np.stack(
            [q[:, 0] / self.su + self.mu, q[:, 1] / self.sv + self.mv, q[:, 2] / self.ELEV_STEP_MM + self.kc], axis=1
        )

    def render(
        self, image_to_base: np.ndarray, d: np.ndarray, t: float, nl: NoiseConfig, focus_base: np.ndarray | None = None
    ) -> np.ndarray:
        """The 8-bit frame for the plane at pose ``image_to_base`` and displacement d (mm)."""
        d32 = np.asarray(d, dtype=np.float32)
        coarse = self.tissue_map(image_to_base, d, t, nl)
        lo, hi = int(coarse[..., 2].min()), min(int(coarse[..., 2].max()) + 1, self.n_layers - 1)
        for k in range(lo, hi + 1):  # bilinear interpolation stays within the grid's range
            self.build_layer(k)
        mu, mv, layer = self._upscale(coarse)
        k0 = layer.astype(np.intp)  # >= 0: the floor; intp, so that indexing converts nothing
        w1 = layer - k0.astype(np.float32)
        mx = mu + self.tile_x[k0]
        my = mv + self.tile_y[k0]
        c0 = cv2.remap(self.atlas, mx, my, cv2.INTER_LINEAR)
        mx += np.float32(self.tile_w)  # layer k0 + 1: the next tile to the right
        c1 = cv2.remap(self.atlas, mx, my, cv2.INTER_LINEAR)
        # complex, not the envelope: the echo is band-limited by the point-spread function, its
        # envelope is not (interpolating that smoothed the speckle's dark spots: 10 % less contrast)
        re0: np.ndarray = np.ascontiguousarray(c0[..., 0])
        im0: np.ndarray = np.ascontiguousarray(c0[..., 1])
        re1: np.ndarray = np.ascontiguousarray(c1[..., 0])
        im1: np.ndarray = np.ascontiguousarray(c1[..., 1])
        # two layers that correlate 0.95 (at the beam waist; more elsewhere), blended linearly: the
        # speckle's amplitude between them dips 1.3 % at most
        re1 -= re0
        re1 *= w1
        re0 += re1
        im1 -= im0
        im1 *= w1
        im0 += im1
        grid_re, grid_im = re0, im0
        if nl.nf4 > 0 and focus_base is not None:
            bre, bim = np.zeros_like(grid_re), np.zeros_like(grid_im)
            self._bubbles(bre, bim, image_to_base, focus_base, t, nl.nf4)
            grid_re += self._psf(bre)
            grid_im += self._psf(bim)
        return self.finish(grid_re, grid_im, image_to_base, d32, nl)
