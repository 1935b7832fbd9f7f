"""The simulated patient: a 3-D point-scatterer phantom of a kidney and its surroundings.

Material coordinates are the base frame at t = 0 (mm). Tissue classes are analytic shapes
around the kidney centre ``c``: the kidney is an ellipsoid (long axis along base x, the body
axis, as the NIUTS centre probe sees it) with a bright capsule, a cortex, dark medullary
pyramids and a hyperechoic sinus; around it liver-like parenchyma with a few vessels
(anechoic); near the skin the abdominal wall (fat, muscle with fibres, bright fasciae).
Optional: a kidney stone (bright, casts an acoustic shadow) and a rib (a shadow from the wall).

Motion: every scatterer moves by ``f(p) * d(t)``, d the respiratory displacement
(:mod:`.patient`) and f a smooth weight: 1 in and near the kidney, falling smoothly to 0.15 in
the abdominal wall, so neighbouring tissue slides and stretches rather than tears. The
ground truth of any tissue point is ``p + f(p) d(t)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# echogenicity (relative backscatter amplitude) per class
ECHO = {
    "liver": 1.0,
    "vessel": 0.05,
    "wall_fat": 0.35,
    "wall_muscle": 0.8,
    "fascia": 3.0,
    "capsule": 4.0,
    "cortex": 0.9,
    "pyramid": 0.25,
    "sinus": 2.6,
    "stone": 12.0,
}


@dataclass(frozen=True)
class PhantomParams:
    """Geometry of the phantom (mm, base frame at t = 0)."""

    kidney_center: tuple[float, float, float] = (0.0, 0.0, 56.0)
    kidney_axes: tuple[float, float, float] = (52.0, 24.0, 26.0)
    wall_depth_mm: float = 22.0
    stone: bool = False
    stone_center: tuple[float, float, float] = (0.0, 0.0, 60.0)
    stone_radius_mm: float = 3.0
    rib: bool = False
    rib_x_mm: float = -35.0  # lateral position of the rib along base x (centre-plane u)
    rib_width_mm: float = 12.0
    density_per_mm3: float = 1.0  # about one scatterer per resolution cell of the scanner
    seed: int = 1


def _ellipsoid_r(p: np.ndarray, c, axes) -> np.ndarray:
    q = (p - np.asarray(c)) / np.asarray(axes)
    return np.sqrt((q * q).sum(axis=1))


class Phantom:
    """Scatterers (material positions, amplitudes, motion weights) inside given boxes."""

    def __init__(self, params: PhantomParams, boxes: list[tuple[np.ndarray, np.ndarray]]):
        self.p = params
        rng = np.random.default_rng(params.seed)
        pos: list[np.ndarray] = []
        for lo, hi in boxes:
            n = int(np.prod(hi - lo) * params.density_per_mm3)
            pts = (lo + rng.random((n, 3)) * (hi - lo)).astype(np.float32)
            pos.append(pts)
        self.pos = np.concatenate(pos)
        echo = self.echogenicity(self.pos.astype(float))
        # complex Gaussian amplitudes: fully developed speckle, plus a few strong reflectors
        amp = echo * rng.rayleigh(1.0, len(self.pos))
        self.amp = amp.astype(np.float32)
        self.phase0 = rng.uniform(0, 2 * np.pi, len(self.pos)).astype(np.float32)
        self.f = self.motion_weight(self.pos.astype(float)).astype(np.float32)

    # -- anatomy ------------------------------------------------------------------------
    def echogenicity(self, p: np.ndarray) -> np.ndarray:
        """Relative backscatter of material points p (N x 3)."""
        pp = self.p
        e = np.full(len(p), ECHO["liver"])
        z = p[:, 2]
        # abdominal wall: fat, then muscle with fibres, bright fasciae between
        wall = z < pp.wall_depth_mm
        e[wall & (z < 8)] = ECHO["wall_fat"]
        muscle = wall & (z >= 10)
        fibres = 0.6 + 0.4 * np.cos(2 * np.pi * z / 1.6) ** 2
        e[muscle] = ECHO["wall_muscle"] * fibres[muscle]
        for zf in (8.5, pp.wall_depth_mm - 0.8):
            e[np.abs(z - zf) < 0.6] = ECHO["fascia"]
        # liver vessels: a few anechoic tubes along y and x
        for centre, radius, axis in (
            ((25.0, 0.0, 40.0), 3.5, 1),
            ((-30.0, 0.0, 95.0), 5.0, 1),
            ((0.0, 30.0, 100.0), 4.0, 0),
        ):
            d = p - np.asarray(centre)
            d[:, axis] = 0
            e[(np.sqrt((d * d).sum(1)) < radius) & ~wall] = ECHO["vessel"]
        # kidney
        r = _ellipsoid_r(p, pp.kidney_center, pp.kidney_axes)
        kid = r < 1.0
        e[kid] = ECHO["cortex"]
        e[np.abs(r - 1.0) < 0.05] = ECHO["capsule"]
        r_sinus = _ellipsoid_r(p, pp.kidney_center, np.asarray(pp.kidney_axes) * (0.55, 0.35, 0.38))
        # medullary pyramids: dark ellipsoids in a ring between cortex and sinus
        c = np.asarray(pp.kidney_center)
        for k in range(8):
            a = 2 * np.pi * k / 8
            pc = c + np.array([0.62 * pp.kidney_axes[0] * np.cos(a), 0.0, 0.62 * pp.kidney_axes[2] * np.sin(a)])
            for dy in (-0.4 * pp.kidney_axes[1], 0.4 * pp.kidney_axes[1]):
                q = pc + (0.0, dy, 0.0)
                e[(_ellipsoid_r(p, q, (7.0, 6.0, 6.0)) < 1.0) & kid] = ECHO["pyramid"]
        sinus = (r_sinus < 1.0) & kid
        e[sinus] = ECHO["sinus"] * (0.5 + 0.5 * np.cos(p[sinus, 0] / 2.3) ** 2)  # fat lobules
        if pp.stone:
            e[_ellipsoid_r(p, pp.stone_center, (pp.stone_radius_mm,) * 3) < 1.0] = ECHO["stone"]
        return e

    def motion_weight(self, p: np.ndarray) -> np.ndarray:
        """f(p): 1 in and around the kidney, smoothly down to 0.15 in the abdominal wall."""
        z = p[:, 2]
        depth_w = 0.15 + 0.85 / (1.0 + np.exp(-(z - (self.p.wall_depth_mm + 8.0)) / 3.0))
        r = _ellipsoid_r(p, self.p.kidney_center, self.p.kidney_axes)
        near = np.exp(-(np.clip(r - 1.0, 0, None) ** 2) / (2 * 0.6**2))  # liver slides past the kidney
        return depth_w * (0.75 + 0.25 * near)

    def position(self, p_material: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ground truth: where material points are for the displacement d (mm)."""
        p = np.atleast_2d(np.asarray(p_material, dtype=float))
        return p + self.motion_weight(p)[:, None] * np.asarray(d)[None, :]
