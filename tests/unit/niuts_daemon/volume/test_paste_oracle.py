"""The vectorised paste against a plain sequential transcription of PLUS's loops (pixel by pixel,
corner 7..0, integer fixed point), on random small frames and poses with many overlapping writes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from niuts_daemon.volume.paste import Grid, paste_frame
from niuts_daemon.volume.plusconfig import ReconParams

ONE = 1 << 14


def _fx(v: float) -> int:
    return round(v * ONE)  # Python's round is half to even, like PLUS's double -> fixed conversion


def _mul(a: int, b: int) -> int:
    return (a * b + (ONE >> 1)) >> 14


def _oracle(frames, mats, shape_xyz, interp, mode):
    nx, ny, nz = shape_xyz
    out = np.zeros((nz, ny, nx), np.int64)
    acc = np.zeros((nz, ny, nx), np.int64)
    for img, m in zip(frames, mats, strict=True):
        f = [[_fx(m[r][c]) for c in range(4)] for r in range(3)]
        h, w = img.shape
        for y in range(h):
            for x in range(w):
                p = [f[r][3] + y * f[r][1] + x * f[r][0] for r in range(3)]
                v = int(img[y, x])
                if interp == "NEAREST_NEIGHBOR":
                    i, j, k = ((c + (ONE >> 1)) >> 14 for c in p)
                    if not (0 <= i < nx and 0 <= j < ny and 0 <= k < nz):
                        continue
                    if mode == "LATEST":
                        out[k, j, i] = v
                    elif mode == "MAXIMUM":
                        out[k, j, i] = max(out[k, j, i], v)
                    else:
                        a = acc[k, j, i]
                        if a <= 65535 - 256:
                            out[k, j, i] = (v * 256 + out[k, j, i] * a) // (a + 256)
                            acc[k, j, i] = min(a + 256, 65535)
                    continue
                b = [c >> 14 for c in p]
                fr = [c - (bb << 14) for c, bb in zip(p, b, strict=True)]
                up = [bb + (ff != 0) for bb, ff in zip(b, fr, strict=True)]
                if min(b) < 0 or up[0] >= nx or up[1] >= ny or up[2] >= nz:
                    continue
                rx, ry, rz = (ONE - ff for ff in fr)
                fx, fy, fz = fr
                yz = {(0, 0): _mul(ry, rz), (0, 1): _mul(ry, fz), (1, 0): _mul(fy, rz), (1, 1): _mul(fy, fz)}
                for jj in range(7, -1, -1):
                    ux, uy, uz = jj >> 2 & 1, jj >> 1 & 1, jj & 1
                    wgt = _mul(fx if ux else rx, yz[(uy, uz)])
                    if wgt == 0:
                        continue
                    i, j, k = b[0] + ux, b[1] + uy, b[2] + uz
                    if mode in ("LATEST", "MAXIMUM"):
                        if wgt >= ONE >> 3 and (mode == "LATEST" or v > out[k, j, i]):
                            out[k, j, i] = v
                    else:
                        a = acc[k, j, i]
                        r = round(a / 256 * ONE)
                        tot = wgt + r
                        q = round((wgt * v + r * out[k, j, i]) / tot * ONE)
                        out[k, j, i] = min(max((q + (ONE >> 1)) >> 14, 0), 255)
                        na = tot * 256
                        acc[k, j, i] = 65535 if na >= 65535 * ONE else (na + (ONE >> 1)) >> 14
    return out


def _pose(rng):
    a, b, c = rng.uniform(-math.pi, math.pi, 3)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ rx * rng.uniform(0.3, 0.9)  # pixels smaller than voxels: many writes per voxel
    m[:3, 3] = rng.uniform(2.0, 5.0, 3)
    return m


@pytest.mark.parametrize("interp", ["NEAREST_NEIGHBOR", "LINEAR"])
@pytest.mark.parametrize("mode", ["LATEST", "MAXIMUM", "MEAN"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_paste_equals_the_sequential_loops(interp, mode, seed):
    rng = np.random.default_rng(seed)
    shape = (8, 7, 6)
    frames = [rng.integers(0, 256, (9, 10), dtype=np.uint8) for _ in range(4)]
    mats = [_pose(rng) for _ in frames]
    params = ReconParams(spacing=(1.0, 1.0, 1.0), interpolation=interp, compounding=mode)
    grid = Grid(np.zeros(shape[::-1], np.uint8), np.zeros(shape[::-1], np.uint16), np.zeros(3), np.ones(3))
    mask = np.ones((9, 10), bool)
    for img, m in zip(frames, mats, strict=True):
        paste_frame(grid, img, m, mask, params)
    want = _oracle(frames, mats, shape, interp, mode)
    assert (want > 0).sum() > 20  # the poses really land in the grid
    assert np.array_equal(grid.data.astype(np.int64), want)
