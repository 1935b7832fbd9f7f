"""The breast phantom of the simulated room: a hypoechoic lesion of known shape in breast tissue.

Tang et al.'s patient lies prone over the robot, the breast in its water tank, the beam going
up (+z) through the water and the skin into the breast. The scatterers are the kidney phantom's
(:class:`~simroom.phantom.Phantom`: uniform random positions, Rayleigh amplitudes, random
phases, the same scanners render them); only the anatomy differs:

* below ``skin_z_mm`` water (almost anechoic), then the skin (a bright 1.5 mm band), 4 mm of
  subcutaneous fat (hypoechoic), then glandular tissue with a few fat lobules, kept 4 mm or
  more from the lesion so they never touch its boundary;
* the lesion: :class:`niuts_daemon.planning.phantom.Ellipsoid` (centre, semi-axes, a yaw about
  z), the same shape the offline workflow's simulated volumes use, with ``lesion_echo`` times
  the glandular tissue's backscatter.

Motion: the whole breast moves rigidly (motion weight 1 everywhere) by the room's displacement:
the breathing (zero for this patient, in practice) plus an optional slow drift
(:func:`drift_at`). The lesion's true centre at room time t is ``center + d(t)``.
"""

from __future__ import annotations

import numpy as np

from niuts_daemon.config import BreastConfig, NoiseConfig
from niuts_daemon.planning.phantom import Ellipsoid
from simroom.phantom import Phantom, PhantomParams

ECHO = {"water": 0.03, "skin": 3.0, "fat": 0.45, "gland": 1.0}
SKIN_MM = 1.5
FAT_MM = 4.0
LOBULE_CLEARANCE_MM = 4.0


def lesion_of(b: BreastConfig) -> Ellipsoid:
    """The configured lesion as the offline workflow's ellipsoid (base frame at t = 0)."""
    x, y, z = b.lesion_center_mm
    a, c, e = b.lesion_semi_axes_mm
    return Ellipsoid((x, y, z), (a, c, e), b.lesion_yaw_deg)


def drift_at(b: BreastConfig, t: float) -> np.ndarray:
    """The breast's drift at room time t (s): ``drift_mm`` reached linearly over ``drift_s``."""
    return np.asarray(b.drift_mm, dtype=float) * min(max(t, 0.0) / b.drift_s, 1.0)


def breast_boxes(b: BreastConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The material the planes may see: ``half_width_mm`` about the lesion along x and y, from
    10 mm of water below the skin to ``half_width_mm`` above the lesion, grown by the drift."""
    c = np.asarray(b.lesion_center_mm, dtype=float)
    grow = np.abs(np.asarray(b.drift_mm, dtype=float))
    lo = np.array([c[0] - b.half_width_mm, c[1] - b.half_width_mm, b.skin_z_mm - 10.0]) - grow
    hi = np.array([c[0] + b.half_width_mm, c[1] + b.half_width_mm, c[2] + b.half_width_mm]) + grow
    return [(lo, hi)]


class BreastPhantom(Phantom):
    """Scatterers of breast tissue around a lesion (see the module docstring)."""

    def __init__(self, breast: BreastConfig, seed: int = 1):
        self.breast = breast
        self.lesion = lesion_of(breast)
        rng = np.random.default_rng(seed + 4242)
        lo, hi = breast_boxes(breast)[0]
        lobules = []
        for _ in range(60):  # fat lobules in the gland, none near the lesion
            centre = lo + rng.random(3) * (hi - lo)
            centre[2] = max(centre[2], breast.skin_z_mm + SKIN_MM + FAT_MM + 2.0)
            axes = rng.uniform(2.0, 4.5, 3)
            near = Ellipsoid(
                self.lesion.center,
                tuple(float(a) + float(axes.max()) + LOBULE_CLEARANCE_MM for a in self.lesion.semi_axes),  # type: ignore[arg-type]
                self.lesion.yaw_deg,
            )
            if not near.inside(centre[None, :])[0]:
                lobules.append((centre, axes))
        self.lobules = lobules
        # no stone, no rib: the scanners' shadows (NF2) have nothing to cast
        super().__init__(PhantomParams(stone=False, rib=False, seed=seed), breast_boxes(breast))

    def echogenicity(self, p: np.ndarray) -> np.ndarray:
        """Relative backscatter of material points p (N x 3)."""
        z = p[:, 2]
        skin = self.breast.skin_z_mm
        e = np.full(len(p), ECHO["gland"])
        for centre, axes in self.lobules:
            q = (p - centre) / axes
            e[(q * q).sum(axis=1) < 1.0] = ECHO["fat"]
        e[z < skin + SKIN_MM + FAT_MM] = ECHO["fat"]
        e[z < skin + SKIN_MM] = ECHO["skin"]
        e[z < skin] = ECHO["water"]
        e[self.lesion.inside(p)] = self.breast.lesion_echo
        return e

    def motion_weight(self, p: np.ndarray) -> np.ndarray:
        """1 everywhere: the breast moves (drifts) as a whole."""
        return np.ones(len(np.atleast_2d(p)))


def set_gain(scanner, image_to_base: np.ndarray) -> None:
    """Set the scanner's reference level (its gain) on a frame through the lesion, as a
    sonographer sets it on the tissue: the room's first frame, at the robot's home, may see only
    the water below the skin, and a gain set on water would saturate the breast."""
    scanner.ref = None
    scanner.render(image_to_base, np.zeros(3), 0.0, NoiseConfig(nf1=0, nf2=0, nf3=0, nf4=0, nf5=0, nf6=0))
