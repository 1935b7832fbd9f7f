"""A second simulator for scoring the tracker: point scatterers convolved with a point-spread function.

Nothing here is shared with ``simroom`` (the project's own simulator, whose images the tracker
was developed on): the image model is a field of point scatterers in material coordinates,
displaced by a breathing motion field, weighted by an elevational beam profile (out-of-plane
motion decorrelates the speckle, NF3), splatted onto the pixel grid and convolved with a
complex Gabor point-spread function (axial carrier, Gaussian envelope, the usual first-order
model of a linear-array PSF), then envelope-detected and log-compressed. On top:

* irregular breathing: every cycle its own period and depth, Lujan's cos^2n shape with its own
  n, a slow baseline drift;
* tissues that move differently: an abdominal wall above a wavy boundary moves a fifth as much
  as the organ below it (a sliding interface, a shear zone for ROIs drawn across it);
* a kidney stone (strong scatterers) with its acoustic shadow below, both moving with the organ;
  a rib's shadow fixed to the probe;
* bubbles (NF4): bright points streaming through the near field for a few seconds;
* contact loss (NF6): a second of near-black frames;
* electronic noise (NF1).

Truth: the material point under an ROI's centre in the first frame, moved by the motion field.
Pure numpy and OpenCV; a 360x280 frame costs about 10 ms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

W, H = 360, 280
MARGIN = 40


@dataclass(frozen=True)
class PsfOptions:
    """One scenario of the PSF world."""

    seed: int = 1
    organ_pp_px: tuple[float, float] = (4.0, 14.0)  # organ excursion per breath (x, y), px
    period_s: float = 4.2
    period_jitter: float = 0.12  # relative s.d. of a cycle's period
    depth_jitter: float = 0.12  # relative s.d. of a cycle's depth
    drift_px_s: tuple[float, float] = (0.03, 0.06)
    elevation: float = 0.35  # out-of-plane shift at full breath, in elevational beam widths
    stone: bool = True
    rib: bool = True
    noise: float = 0.05  # NF1, fraction of the mean envelope
    bubbles: tuple[float, float] | None = None  # (start s, duration s)
    contact_loss: tuple[float, float] | None = None  # (start s, duration s)
    extra: dict = field(default_factory=dict)


class PsfWorld:
    """Renders frames and knows where every material point is."""

    def __init__(self, o: PsfOptions, duration_s: float):
        self.o = o
        rng = np.random.default_rng(o.seed)
        self.rng = rng
        n = int(0.6 * (W + 2 * MARGIN) * (H + 2 * MARGIN))
        self.m = np.column_stack([rng.uniform(-MARGIN, W + MARGIN, n), rng.uniform(-MARGIN, H + MARGIN, n)])
        self.z = rng.uniform(-1.5, 1.5, n)  # elevational position, beam widths
        echo = 0.6 + 0.4 * cv2.GaussianBlur(rng.normal(size=(H + 2 * MARGIN, W + 2 * MARGIN)), (0, 0), 12) * 4
        ix = np.clip((self.m[:, 0] + MARGIN).astype(int), 0, W + 2 * MARGIN - 1)
        iy = np.clip((self.m[:, 1] + MARGIN).astype(int), 0, H + 2 * MARGIN - 1)
        self.amp = rng.rayleigh(1.0, n) * np.clip(echo[iy, ix], 0.2, 2.0)
        self.wall = self._is_wall(self.m)
        self.amp[self.wall] *= 1.4  # the wall's muscle is brighter than the organ
        vessel = ((self.m[:, 0] - 250) / 22) ** 2 + ((self.m[:, 1] - 200) / 12) ** 2 < 1
        self.amp[vessel] *= 0.08  # a vessel: nearly anechoic
        self.stone_c = np.array([150.0, 150.0])
        if o.stone:
            d = np.hypot(*((self.m - self.stone_c) / (7.0, 4.0)).T)
            self.amp[d < 1] *= 9.0
        # breathing: cycles with their own period, depth and shape
        t, cycles = 0.0, []
        while t < duration_s + 10:
            per = o.period_s * max(0.5, 1 + o.period_jitter * rng.normal())
            cycles.append((t, per, max(0.4, 1 + o.depth_jitter * rng.normal()), int(rng.integers(1, 4))))
            t += per
        self.cycles = np.array(cycles)
        self.bubbles = rng.uniform((0, 0), (W, 70), (60, 2))
        psf_x, psf_y = np.meshgrid(np.arange(-7, 8), np.arange(-6, 7))
        env = np.exp(-(psf_x**2) / (2 * 2.2**2) - psf_y**2 / (2 * 1.3**2))
        self.psf_re = (env * np.cos(2 * np.pi * psf_y / 3.2)).astype(np.float32)
        self.psf_im = (env * np.sin(2 * np.pi * psf_y / 3.2)).astype(np.float32)
        self.sign = rng.choice([-1.0, 1.0], n)  # the scatterers' phase, as a sign on the real PSF's splat

    def _is_wall(self, p: np.ndarray) -> np.ndarray:
        return p[:, 1] < 62 + 8 * np.sin(p[:, 0] / 45.0)

    def breath(self, t: float) -> float:
        """Breathing state 0 (end-exhale) .. ~1 (end-inhale) at t."""
        k = int(np.searchsorted(self.cycles[:, 0], t, side="right") - 1)
        t0, per, depth, n = self.cycles[max(k, 0)]
        return float(depth * (1 - np.cos(np.pi * (t - t0) / per) ** (2 * int(n))))

    def displacement(self, m: np.ndarray, t: float) -> np.ndarray:
        """Where material points m are displaced at t (px)."""
        b = self.breath(t)
        o = self.o
        organ = np.asarray(o.organ_pp_px) * (1.0 - 0.15 * (m[:, 1:2] - 140) / 140)
        wall = np.asarray(o.organ_pp_px) * 0.2
        # the interface slides within a few px: a thin sheared layer, no gap opens
        k = 1.0 / (1.0 + np.exp(-(m[:, 1:2] - 62 - 8 * np.sin(m[:, 0:1] / 45.0)) / 1.5))
        drift = np.asarray(o.drift_px_s) * t + np.array([0.0, 1.5 * np.sin(2 * np.pi * t / 45.0)])
        return b * (k * organ + (1 - k) * wall) + drift

    def track_point(self, c: np.ndarray, t0: float, ts: np.ndarray) -> np.ndarray:
        """The image positions at ts of the material point imaged at c at time t0."""
        m = np.asarray(c, dtype=float)[None, :].copy()
        for _ in range(20):  # m + d(m, t0) = c, by fixed-point iteration (d is smooth, small gradient)
            m = c[None, :] - self.displacement(m, t0)
        return np.array([(m + self.displacement(m, t))[0] for t in ts])

    def render(self, t: float) -> np.ndarray:
        """The 8-bit B-mode frame at t."""
        o = self.o
        b = self.breath(t)
        p = self.m + self.displacement(self.m, t)
        w = np.exp(-(((self.z - o.elevation * b) / 0.6) ** 2)) * self.amp * self.sign
        if o.stone:  # the stone's shadow: behind it (deeper), moving with it
            sc = self.stone_c + self.displacement(self.stone_c[None, :], t)[0]
            behind = (p[:, 1] > sc[1] + 4) & (np.abs(p[:, 0] - sc[0]) < 6 + 0.05 * (p[:, 1] - sc[1]))
            w = np.where(behind, w * 0.12, w)
        grid = _splat(p, w)
        re = cv2.filter2D(grid, -1, self.psf_re, borderType=cv2.BORDER_CONSTANT)
        im = cv2.filter2D(grid, -1, self.psf_im, borderType=cv2.BORDER_CONSTANT)
        env = np.sqrt(re * re + im * im)
        if o.bubbles is not None and o.bubbles[0] <= t < o.bubbles[0] + o.bubbles[1]:
            bp = self.bubbles + np.array([0.0, 25.0]) * (t - o.bubbles[0])
            bp[:, 1] %= 90
            env += cv2.GaussianBlur(_splat(bp, np.full(len(bp), 400.0)), (0, 0), 1.2)
        if o.rib:  # fixed to the probe: a rib at 45 px depth shadows a band of columns
            x = np.arange(W)
            band = 1 - 0.88 / (1 + np.exp(-(x - 292) / 2.0)) / (1 + np.exp((x - 332) / 2.0))
            env[45:] *= band[None, :].astype(np.float32)
        mean = self._mean if hasattr(self, "_mean") else float(env.mean()) + 1e-6
        self._mean = mean  # the first frame's level: the scanner's gain does not follow a lost contact
        if o.contact_loss is not None and o.contact_loss[0] <= t < o.contact_loss[0] + o.contact_loss[1]:
            env *= 0.01  # no coupling: the tissue's echo is gone, the electronic noise stays
        env += np.abs(self.rng.normal(0, max(o.noise, 0.02) * mean, env.shape)).astype(np.float32)
        db = 20 * np.log10(env / (6 * mean) + 1e-4)
        return np.clip((db + 45) / 45 * 255, 0, 255).astype(np.uint8)


def _splat(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Bilinear splat of weights w at sub-pixel positions p onto the W x H grid (float32)."""
    x, y = p[:, 0], p[:, 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    out = np.zeros(W * H, np.float64)
    for dx, dy, k in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        out += np.bincount(yi[ok] * W + xi[ok], weights=(w * k)[ok], minlength=W * H)
    return out.reshape(H, W).astype(np.float32)
