"""Sub-pixel peak: the 2-D quadratic fit finds a diagonal peak's vertex, where separate
parabolas in x and y are pulled towards the axes."""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.tracking.ncc import _parabola, peak, subpixel


def diagonal_peak(cx: float, cy: float, size: int = 11) -> np.ndarray:
    """A smooth peak at (cx, cy), long along the diagonal (like the echo of an oblique wire)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    u, v = ((xx - cx) + (yy - cy)) / np.sqrt(2), ((xx - cx) - (yy - cy)) / np.sqrt(2)
    return np.exp(-(u**2) / (2 * 3.0**2) - v**2 / (2 * 1.0**2)).astype(np.float32)


@pytest.mark.parametrize("cx, cy", [(5.3, 4.8), (4.6, 5.4), (5.0, 5.0), (5.45, 5.1), (5.2, 5.2)])
def test_the_2d_fit_finds_a_diagonal_peak_that_separate_parabolas_miss(cx, cy):
    sc = diagonal_peak(cx, cy)
    x, y, s = peak(sc)
    by, bx = np.unravel_index(np.argmax(sc), sc.shape)
    sep = (
        bx + _parabola(sc[by, bx - 1], sc[by, bx], sc[by, bx + 1]),
        by + _parabola(sc[by - 1, bx], sc[by, bx], sc[by + 1, bx]),
    )
    err = np.hypot(x - cx, y - cy)
    assert err < 0.16  # a Gaussian is not a quadratic: a small bias remains ...
    if (cx, cy) != (5.0, 5.0):
        assert err < 0.6 * np.hypot(sep[0] - cx, sep[1] - cy)  # ... well under the separate parabolas'


def test_flat_saddle_and_edge_peaks_fall_back_and_stay_within_half_a_pixel():
    flat = np.ones((5, 5), np.float32)
    assert subpixel(flat, 2, 2, 1.0) == (2.0, 2.0)
    edge = diagonal_peak(0.2, 5.0)
    x, y = subpixel(edge, 0, 5, float(edge[5, 0]))
    assert x == 0.0 and abs(y - 5.0) <= 0.5
    saddle = np.array([[0, 1, 0], [-1, 0.5, -1], [0, 1, 0]], np.float32)  # a ridge along y, no maximum
    x, y = subpixel(saddle, 1, 1, 0.5)
    assert abs(x - 1) <= 0.5 and abs(y - 1) <= 0.5
