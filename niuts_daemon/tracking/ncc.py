"""Fast masked normalised correlation (NIUTS eq. 1-3 restricted to the template's mask).

For a template T with mask M (1 = pixel used, n = sum M) and an image patch F at (u, v)::

    R(u, v) = sum M (F - Fm)(T - Tm) / sqrt( sum M (F - Fm)^2 * sum M (T - Tm)^2 )

with Fm, Tm the means under the mask. With T' = M (T - Tm) (zero mean under the mask) the
numerator is corr(F, T'), and ``sum M (F - Fm)^2 = corr(F^2, M) - corr(F, M)^2 / n``. So a
score map needs three correlations of the search region: with T', with M and, of F^2, with M.
Everything about the template (T', |T'|, the spectra of T' and M) is computed once, when the
template is prepared for a region size, not per frame as OpenCV's masked ``matchTemplate``
does. Per frame: two forward and three inverse real DFTs (one forward and one inverse plus
two integral images for an all-ones mask).

Scores where the masked patch is (nearly) constant are set to -1, never NaN or inf: a black
shadow or lost contact can never become a match.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: a masked patch whose variance per pixel is below this (grey levels^2) has no texture
MIN_VARIANCE = 1e-2


class PreparedTemplate:
    """A template (and mask) prepared for search regions of one size."""

    def __init__(self, template: np.ndarray, mask: np.ndarray | None, region_shape: tuple[int, int]):
        t = np.asarray(template, dtype=np.float64)
        self.h, self.w = t.shape
        H, W = region_shape
        if H < self.h or W < self.w:
            raise ValueError(f"region {W}x{H} smaller than the template {self.w}x{self.h}")
        self.region_shape = (H, W)
        self.out_shape = (H - self.h + 1, W - self.w + 1)
        m = np.ones_like(t) if mask is None else (np.asarray(mask) > 0).astype(np.float64)
        self.n = float(m.sum())
        if self.n < 4:
            raise ValueError("the mask leaves fewer than 4 template pixels")
        tm = (t * m).sum() / self.n
        tp = m * (t - tm)
        self.t_norm = float(np.sqrt((tp * tp).sum()))
        if self.t_norm < 1e-6:
            raise ValueError("the template is constant under its mask: nothing to correlate")
        self.full_mask = mask is None or bool(np.all(m > 0))
        self.dft_shape = (cv2.getOptimalDFTSize(H), cv2.getOptimalDFTSize(W))
        self._spec_t = self._spectrum(tp)
        self._spec_m = None if self.full_mask else self._spectrum(m)

    def _spectrum(self, a: np.ndarray) -> np.ndarray:
        pad = np.zeros(self.dft_shape, np.float32)
        pad[: a.shape[0], : a.shape[1]] = a
        return cv2.dft(pad)

    def _corr(self, spec_f: np.ndarray, spec_k: np.ndarray) -> np.ndarray:
        prod = cv2.mulSpectrums(spec_f, spec_k, 0, conjB=True)
        # only the first out_shape[0] rows of the result are valid: let the DFT skip the rest
        out = cv2.dft(prod, flags=cv2.DFT_INVERSE | cv2.DFT_SCALE | cv2.DFT_REAL_OUTPUT, nonzeroRows=self.out_shape[0])
        return out[: self.out_shape[0], : self.out_shape[1]]

    def spectra(self, region: np.ndarray) -> RegionSpectra:
        """The region's own DFTs (of F and of F^2), which every template prepared for this
        region and DFT size shares: a phase bank's entries each need only their inverse DFTs."""
        if region.shape != self.region_shape:
            raise ValueError(f"region shape {region.shape} != prepared {self.region_shape}")
        H, W = self.region_shape
        f = np.zeros(self.dft_shape, np.float32)
        # NCC ignores offsets: centring on 128 keeps the float32 sums of squares well conditioned
        np.subtract(region, np.float32(128.0), out=f[:H, :W], dtype=np.float32)
        return RegionSpectra(self.region_shape, self.dft_shape, f, cv2.dft(f, nonzeroRows=H))

    def scores(self, region: np.ndarray, spectra: RegionSpectra | None = None) -> np.ndarray:
        """The NCC map (float32, out_shape) of the template over a region of region_shape;
        ``spectra``: that region's, from :meth:`spectra` of any template prepared alike (the
        caller's promise: spectra of another region of the same shape would be taken as these)."""
        if spectra is None or spectra.region_shape != self.region_shape or spectra.dft_shape != self.dft_shape:
            spectra = self.spectra(region)
        num = self._corr(spectra.spec_f, self._spec_t)
        h, w = self.h, self.w
        if self.full_mask:
            s1, s2 = spectra.integrals()
            sum1 = (s1[h:, w:] - s1[:-h, w:] - s1[h:, :-w] + s1[:-h, :-w]).astype(np.float32)
            sum2 = (s2[h:, w:] - s2[:-h, w:] - s2[h:, :-w] + s2[:-h, :-w]).astype(np.float32)
        else:
            spec_m = self._spec_m
            if spec_m is None:  # set in __init__ whenever the mask is not full
                raise RuntimeError("PreparedTemplate with a partial mask has no mask spectrum")
            sum1 = self._corr(spectra.spec_f, spec_m)
            sum2 = self._corr(spectra.squared(), spec_m)
        var = sum2 - sum1 * sum1 * np.float32(1.0 / self.n)
        bad = var <= np.float32(MIN_VARIANCE * self.n)
        np.maximum(var, np.float32(MIN_VARIANCE * self.n), out=var)
        r = num / (np.sqrt(var) * np.float32(self.t_norm))
        r[bad] = -1.0
        np.clip(r, -1.0, 1.0, out=r)
        return r


class RegionSpectra:
    """One search region, centred on 128 and zero-padded to a DFT size, with its spectrum; the
    spectrum of its square and its integral images are made when a template first asks."""

    def __init__(self, region_shape, dft_shape, padded: np.ndarray, spec_f: np.ndarray):
        self.region_shape = tuple(region_shape)
        self.dft_shape = tuple(dft_shape)
        self.padded = padded
        self.spec_f = spec_f
        self._spec_f2: np.ndarray | None = None
        self._integrals: tuple[np.ndarray, np.ndarray] | None = None

    def squared(self) -> np.ndarray:
        """The spectrum of F^2 (a partial mask's local sums of squares)."""
        if self._spec_f2 is None:
            self._spec_f2 = cv2.dft(self.padded * self.padded, nonzeroRows=self.region_shape[0])
        return self._spec_f2

    def integrals(self) -> tuple[np.ndarray, np.ndarray]:
        """The integral images of F and F^2 (a full mask's local sums)."""
        if self._integrals is None:
            H, W = self.region_shape
            self._integrals = cv2.integral2(self.padded[:H, :W], sdepth=cv2.CV_64F)
        return self._integrals


def clip_box(
    x0: int, y0: int, x1: int, y1: int, frame_shape: tuple[int, ...], tpl_shape: tuple[int, ...]
) -> tuple[int, int, int, int] | None:
    """The top-left positions of the box (x0, y0, x1, y1, inclusive) that keep a template of
    ``tpl_shape`` inside the frame, or None when none does.

    The one place where a search window meets the frame's edge: every tracker asks here."""
    H, W = frame_shape[:2]
    h, w = tpl_shape[:2]
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W - w, x1), min(H - h, y1)
    if x1 < x0 or y1 < y0:
        return None
    return x0, y0, x1, y1


def search_box(
    cx: float, cy: float, r: int, frame_shape: tuple[int, ...], tpl_shape: tuple[int, ...]
) -> tuple[int, int, int, int] | None:
    """:func:`clip_box` of the top-left positions within +-r px of (cx, cy)."""
    return clip_box(
        math.floor(cx) - r, math.floor(cy) - r, math.ceil(cx) + r, math.ceil(cy) + r, frame_shape, tpl_shape
    )


def _parabola(cm: float, c0: float, cp: float) -> float:
    """Offset of the vertex of the parabola through (-1, cm), (0, c0), (1, cp), within +-0.5."""
    den = cm - 2.0 * c0 + cp
    if not np.isfinite(den) or den >= 0:  # not a maximum
        return 0.0
    return float(np.clip(0.5 * (cm - cp) / den, -0.5, 0.5))


def subpixel(scores: np.ndarray, bx: int, by: int, best: float) -> tuple[float, float]:
    """Parabolic sub-pixel refinement of the integer peak (bx, by) in x and in y."""
    dx = _parabola(scores[by, bx - 1], best, scores[by, bx + 1]) if 0 < bx < scores.shape[1] - 1 else 0.0
    dy = _parabola(scores[by - 1, bx], best, scores[by + 1, bx]) if 0 < by < scores.shape[0] - 1 else 0.0
    return bx + dx, by + dy


def peak(scores: np.ndarray) -> tuple[float, float, float]:
    """Sub-pixel (x, y) and value of the maximum."""
    _, best, _, (bx, by) = cv2.minMaxLoc(scores)
    x, y = subpixel(scores, bx, by, best)
    return x, y, float(best)


_ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-4)
_ECC_PAD = 3  # px of image around the template's box: room for the refinement's +-1 px and its gradient


def refine(
    img: np.ndarray, tpl: np.ndarray, mask: np.ndarray | None, x: float, y: float, max_shift: float = 1.0
) -> tuple[float, float] | None:
    """The template's top-left at (x, y) refined to the continuous maximum of the (masked)
    correlation coefficient: ECC (Evangelidis & Psarakis, 2008; OpenCV's
    ``findTransformECCWithMask``, translation only), started at the correlation peak.

    The parabola through three integer scores per axis is biased towards the integer positions
    and takes noise of its three samples alone; ECC registers the template's every (unmasked)
    pixel by Gauss-Newton on the image's interpolated intensities. None, to keep the peak,
    where there is nothing to refine against: the box plus a margin is not inside the frame,
    the iteration fails or ends more than ``max_shift`` px from where it started (then the
    peak, not ECC's local optimum, is the match)."""
    if not hasattr(cv2, "findTransformECCWithMask"):  # OpenCV < 4.13: no template mask
        return None
    h, w = tpl.shape
    x0, y0 = math.floor(x) - _ECC_PAD, math.floor(y) - _ECC_PAD
    x1, y1 = x0 + w + 2 * _ECC_PAD + 1, y0 + h + 2 * _ECC_PAD + 1
    if x0 < 0 or y0 < 0 or x1 > img.shape[1] or y1 > img.shape[0]:
        return None
    win = img[y0:y1, x0:x1].astype(np.float32)
    warp = np.array([[1.0, 0.0, x - x0], [0.0, 1.0, y - y0]], np.float32)
    tmask = np.full(tpl.shape, 255, np.uint8) if mask is None else np.where(mask > 0, 255, 0).astype(np.uint8)
    try:
        _, found = cv2.findTransformECCWithMask(
            tpl.astype(np.float32),
            win,
            tmask,
            np.full(win.shape, 255, np.uint8),
            warp,
            cv2.MOTION_TRANSLATION,
            _ECC_CRITERIA,
            1,
        )
    except cv2.error:  # uncorrelated or degenerate: the peak stands
        return None
    nx, ny = x0 + float(found[0, 2]), y0 + float(found[1, 2])
    if not (math.isfinite(nx) and math.isfinite(ny)) or abs(nx - x) > max_shift or abs(ny - y) > max_shift:
        return None
    return nx, ny
