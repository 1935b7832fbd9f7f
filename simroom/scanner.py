"""B-mode image formation from the point-scatterer phantom, with the paper's noise factors.

Per frame and plane: the scatterers near the plane (pre-sorted along the plane normal, per
motion-weight bin, so the selection is a few ``searchsorted`` slices) are moved by the
respiratory displacement, projected into the image, weighted by the elevation beam profile
(narrowest at the 60 mm elevation focus), given their two-way phase, splatted bilinearly as
complex amplitudes, convolved with the baseband point-spread function, envelope-detected,
attenuated with depth (partly restored by TGC), made brighter in the centre, and
log-compressed to 8 bits. Noise factors (levels 0..1, see :class:`~niuts_daemon.config.NoiseConfig`):

* NF1 thermal / electronic noise (complex Gaussian before the envelope; speckle is always there)
* NF2 acoustic shadows behind the stone and the rib (when the phantom has them)
* NF3 texture change: out-of-plane decorrelation of the speckle and a pulsating vessel
* NF4 confusing bright bubbles around the focus (as during HIFU irradiation)
* NF5 blur from mechanical oscillation (a lateral motion-blur kernel)
* NF6 loss of acoustic contact (the aperture goes dark from one side)
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from niuts_daemon.config import NoiseConfig
from simroom.phantom import Phantom

SOUND_MM_PER_US = 1.54
F_MHZ = 3.5
WAVELENGTH_MM = SOUND_MM_PER_US / F_MHZ
N_BINS = 16


class PlaneScanner:
    """Renders one imaging plane of a phantom."""

    ELEV_SIGMA0_MM = 1.1  # elevation slice ~2.6 mm FWHM at its focus (3.5 MHz abdominal probe)
    ELEV_FOCUS_MM = 60.0
    ELEV_RAYLEIGH_MM = 25.0
    SLAB_MM = 4.0  # 3.6 sigma of the elevation profile at its focus
    PSF_LAT_MM = 0.45
    PSF_AX_MM = 0.22
    DYNAMIC_RANGE_DB = 55.0

    def __init__(
        self,
        phantom: Phantom,
        width: int,
        height: int,
        spacing: tuple[float, float],
        image_to_base_home: np.ndarray,
        seed: int = 0,
    ):
        self.ph = phantom
        self.W, self.H = width, height
        self.su, self.sv = spacing
        self.normal0 = image_to_base_home[:3, 2].astype(np.float32)
        self.rng = np.random.default_rng(seed)
        n_mat = phantom.pos @ self.normal0
        edges = np.linspace(float(phantom.f.min()), float(phantom.f.max()) + 1e-6, N_BINS + 1)
        self.bin_f = 0.5 * (edges[:-1] + edges[1:])
        self.bin_half = 0.5 * (edges[1] - edges[0])
        b = np.clip(np.digitize(phantom.f, edges) - 1, 0, N_BINS - 1)
        # this plane's own copy of the scatterers, ordered by (bin, normal coordinate), so that
        # every selection is a few contiguous slices (random gathers cost cache misses)
        order = np.lexsort((n_mat, b))
        self.pos = np.ascontiguousarray(phantom.pos[order])
        self.f = np.ascontiguousarray(phantom.f[order])
        self.amp = np.ascontiguousarray(phantom.amp[order])
        self.phase0 = np.ascontiguousarray(phantom.phase0[order])
        self.n_sorted = n_mat[order]
        starts = np.searchsorted(b[order], np.arange(N_BINS + 1))
        self.bins = [(int(starts[k]), int(starts[k + 1])) for k in range(N_BINS)]
        v = np.arange(height, dtype=np.float32)[:, None] * self.sv
        u = (np.arange(width, dtype=np.float32)[None, :] - width / 2) / width
        atten_db = -0.3 * 0.5 * F_MHZ * 2 * v / 10.0  # 0.5 dB/(cm MHz), 70 % restored by TGC
        self.gain = (10 ** (atten_db / 20) * (1.0 + 0.25 * np.cos(np.pi * u))).astype(np.float32)
        lat = cv2.getGaussianKernel(2 * int(3 * self.PSF_LAT_MM / self.su) + 1, self.PSF_LAT_MM / self.su).astype(
            np.float32
        )
        ax = cv2.getGaussianKernel(2 * int(3 * self.PSF_AX_MM / self.sv) + 1, self.PSF_AX_MM / self.sv).astype(
            np.float32
        )
        self.k_lat, self.k_ax = lat, ax
        self.ref: float | None = None
        self.noise_bank = self.rng.standard_normal((4, height + 32, width + 32), dtype=np.float32)

    def select(self, plane_offset: float, d_normal: float) -> list[tuple[int, int]]:
        """Index ranges of the scatterers within the slab around the plane for this displacement."""
        w = self.SLAB_MM + self.bin_half * abs(d_normal)
        c = plane_offset - self.bin_f * d_normal
        # the keys in the array's own dtype: mixed dtypes make searchsorted copy the whole slice
        keys = np.stack([c - w, c + w], axis=1).astype(self.n_sorted.dtype)
        out = []
        for (a, b), k in zip(self.bins, keys, strict=True):
            lo, hi = np.searchsorted(self.n_sorted[a:b], k)
            if hi > lo:
                out.append((a + int(lo), a + int(hi)))
        return out

    def _gather(self, ranges, arr):
        return np.concatenate([arr[a:b] for a, b in ranges]) if ranges else arr[:0]

    def render(
        self, image_to_base: np.ndarray, d: np.ndarray, t: float, nl: NoiseConfig, focus_base: np.ndarray | None = None
    ) -> np.ndarray:
        """The 8-bit frame for the plane at pose ``image_to_base`` and displacement d (mm)."""
        d32 = np.asarray(d, dtype=np.float32)
        grid_re, grid_im = self.scatter_echo(image_to_base, d32, t, nl)
        if nl.nf4 > 0 and focus_base is not None:
            self._bubbles(grid_re, grid_im, image_to_base, focus_base, t, nl.nf4)
        return self.finish(self._psf(grid_re), self._psf(grid_im), image_to_base, d32, nl)

    def scatter_echo(
        self,
        image_to_base: np.ndarray,
        d32: np.ndarray,
        t: float,
        nl: NoiseConfig,
        shape: tuple[int, int] | None = None,
        row0: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The complex echo (real, imaginary) of the scatterers near the plane, before the
        point-spread function, on a grid of ``shape`` (rows, columns; default the image's) whose
        row ``row0`` is the image's top (depth 0)."""
        h, w = shape or (self.H, self.W)
        o = image_to_base[:3, 3].astype(np.float32)
        uh, vh, nh = (image_to_base[:3, i].astype(np.float32) for i in range(3))
        ranges = self.select(float(o @ self.normal0), float(d32 @ self.normal0))
        pos = self._gather(ranges, self.pos)
        f = self._gather(ranges, self.f)
        # project without forming the moved positions: x.a = pos.a + f (d.a) - o.a
        a_u, a_v = uh / np.float32(self.su), vh / np.float32(self.sv)
        u = pos @ a_u
        u += f * np.float32(d32 @ a_u) - np.float32(o @ a_u)
        v = pos @ a_v
        v += f * np.float32(d32 @ a_v) - np.float32(o @ a_v)
        e = pos @ nh
        e += f * np.float32(d32 @ nh) - np.float32(o @ nh)
        inside = (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
        u, v, e = u[inside], v[inside], e[inside]
        amp0 = self._gather(ranges, self.amp)[inside]
        ph0 = self._gather(ranges, self.phase0)[inside]
        depth = (v - np.float32(row0)) * self.sv
        se = self.ELEV_SIGMA0_MM * np.sqrt(1 + ((depth - self.ELEV_FOCUS_MM) / self.ELEV_RAYLEIGH_MM) ** 2)
        amp = amp0 * np.exp(-0.5 * (e / se) ** 2)
        phase = ph0 + np.float32(4 * np.pi / WAVELENGTH_MM) * depth
        if nl.nf3 > 0:  # texture change: speckle decorrelates slowly, as with out-of-plane motion
            phase = phase + np.float32(nl.nf3 * np.pi) * np.sin(np.float32(2 * np.pi * 0.35 * t) + ph0)
        re = amp * np.cos(phase)
        im = amp * np.sin(phase)
        return self._splat(u, v, re, im, (h, w))

    def finish(
        self, grid_re: np.ndarray, grid_im: np.ndarray, image_to_base: np.ndarray, d32: np.ndarray, nl: NoiseConfig
    ) -> np.ndarray:
        """The 8-bit frame from the complex echo after the point-spread function: shadows and
        contact loss, thermal noise, envelope, depth gain, blur, log compression (in place)."""
        trans = self._transmission(image_to_base, d32, nl)
        if trans is not None:
            grid_re *= trans
            grid_im *= trans
        if self.ref is None:
            env0 = cv2.magnitude(grid_re, grid_im)
            self.ref = float(np.median(env0[env0 > 0])) if np.any(env0 > 0) else 1.0
        if nl.nf1 > 0:  # thermal noise: windows of a pre-drawn bank (drawing it per frame costs 2 ms)
            s = np.float32(nl.nf1 * self.ref * 0.5)  # nf1 = 1: noise 6 dB below the mean echo
            k, oy, ox = self.rng.integers(0, 4), self.rng.integers(0, 32), self.rng.integers(0, 32)
            grid_re += self.noise_bank[k, oy : oy + self.H, ox : ox + self.W] * s
            k, oy, ox = self.rng.integers(0, 4), self.rng.integers(0, 32), self.rng.integers(0, 32)
            grid_im += self.noise_bank[k, oy : oy + self.H, ox : ox + self.W] * s
        env: np.ndarray = cv2.magnitude(grid_re, grid_im) * self.gain
        if nl.nf5 > 0:
            n = max(2, int(round(nl.nf5 * 9)))
            env = cv2.blur(env, (n, 1))
        env = np.maximum(env, np.float32(1e-3 * self.ref), out=env)
        return self._log_compress(env)

    def _log_compress(self, env: np.ndarray) -> np.ndarray:
        """The envelope (float32, at least 1e-3 of the reference) to 8-bit grey levels: 20 log10
        of it over the reference, the display's dynamic range, clipped. As ``a ln(env) + b``
        with OpenCV's log: a quarter of numpy's log10's time (1.42 -> 0.36 ms a 400x300
        plane); in 60 frames of both default planes 84 of 14.4 million pixels came out one grey
        level apart from ``20 log10(env / ref)`` (rounding at the truncation), none more."""
        dr = self.DYNAMIC_RANGE_DB
        ref = self.ref if self.ref is not None else 1.0  # finish() measures it before the first frame
        a = np.float32(20.0 / math.log(10.0) * 255.0 / dr)
        b = np.float32((-20.0 * math.log10(ref) + 0.55 * dr) * 255.0 / dr)
        out: np.ndarray = np.asarray(cv2.log(env), dtype=np.float32)
        np.multiply(out, a, out=out)
        np.add(out, b, out=out)
        return np.clip(out, 0, 255, out=out).astype(np.uint8)

    def _psf(self, grid: np.ndarray) -> np.ndarray:
        """``grid`` convolved with the point-spread function (lateral and axial kernels)."""
        return cv2.sepFilter2D(grid, -1, self.k_lat, self.k_ax)

    def _splat(self, u, v, re, im, shape: tuple[int, int]):
        h, w = shape
        iu = u.astype(np.int32)
        iv = v.astype(np.int32)
        fu = u - iu
        fv = v - iv
        n = w * h
        base = iv * w + iu
        gre = np.zeros(n, np.float64)
        gim = np.zeros(n, np.float64)
        for off, wt in ((0, (1 - fu) * (1 - fv)), (1, fu * (1 - fv)), (w, (1 - fu) * fv), (w + 1, fu * fv)):
            gre += np.bincount(base + off, weights=re * wt, minlength=n)[:n]
            gim += np.bincount(base + off, weights=im * wt, minlength=n)[:n]
        return gre.astype(np.float32).reshape(h, w), gim.astype(np.float32).reshape(h, w)

    def _column_shadow(self, image_to_base, center_base, radius, trans, strength):
        """Shadow below a sphere/cylinder cross-section: columns whose beam passes within
        ``radius`` of ``center_base`` are dark below it (soft-edged)."""
        inv = np.linalg.inv(image_to_base)
        c = inv @ np.append(center_base, 1.0)  # centre in image mm (u, v, elevation)
        if abs(c[2]) > radius + 2 * self.ELEV_SIGMA0_MM:
            return
        chord = np.sqrt(max(radius**2 - max(abs(c[2]) - self.ELEV_SIGMA0_MM, 0) ** 2, 0.0))
        u_mm = np.arange(self.W) * self.su
        dist = np.abs(u_mm - c[0])
        col = np.clip((chord - dist) / (0.5 * radius) + 0.5, 0, 1)  # 1 inside the chord, soft edge
        v_px = int(np.clip((c[1] + 0.9 * radius) / self.sv, 0, self.H))  # from its far side down
        trans[v_px:, :] *= (1 - strength * col)[None, :].astype(np.float32)

    def _transmission(self, image_to_base, d, nl: NoiseConfig):
        p = self.ph.p
        trans = None
        if nl.nf2 > 0 and (p.stone or p.rib):
            trans = np.ones((self.H, self.W), np.float32)
            if p.stone:
                c = np.asarray(p.stone_center) + self.ph.motion_weight(np.atleast_2d(p.stone_center))[0] * d
                self._column_shadow(image_to_base, c, p.stone_radius_mm, trans, 0.92 * nl.nf2)
            if p.rib:  # a bar along base y under the skin: in each plane, where its beam crosses
                zc = p.wall_depth_mm - 6.0
                f = float(self.ph.motion_weight(np.array([[p.rib_x_mm, 0.0, zc]]))[0])
                for y in np.linspace(-60, 60, 25):  # a cylinder as a row of spheres
                    c = np.array([p.rib_x_mm, y, zc]) + f * d
                    self._column_shadow(image_to_base, c, p.rib_width_mm / 2, trans, 0.95 * nl.nf2)
        if nl.nf6 > 0:
            trans = np.ones((self.H, self.W), np.float32) if trans is None else trans
            lost = int(round(nl.nf6 * self.W))
            ramp = np.clip((np.arange(self.W) - lost) / 15.0 + 1.0, 0, 1) if lost < self.W else np.zeros(self.W)
            trans *= np.maximum(ramp, 0.01).astype(np.float32)[None, :]
        return trans

    def _bubbles(self, gre, gim, image_to_base, focus_base, t, level):
        inv = np.linalg.inv(image_to_base)
        c = inv @ np.append(focus_base, 1.0)
        k = int(t * 7)  # bubbles re-form a few times a second
        rng = np.random.default_rng(k)
        n = int(4 + 10 * level)
        pts = c[:2][None, :] + rng.normal(0, 4.0, size=(n, 2))
        for x, y in pts:
            iu, iv = int(x / self.su), int(y / self.sv)
            if 1 <= iu < self.W - 2 and 1 <= iv < self.H - 2:
                a = float(level * (self.ref or 1.0) * 60 * rng.uniform(0.5, 1.0))
                gre[iv - 2 : iv + 3, iu - 2 : iu + 3] += a
                gim[iv - 2 : iv + 3, iu - 2 : iu + 3] += a * 0.3
