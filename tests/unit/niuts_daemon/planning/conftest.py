"""A simulated breast volume with a hypoechoic ellipsoidal lesion of known shape."""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.planning.phantom import Ellipsoid, breast_volume
from tests.unit.niuts_daemon.volume.conftest import niuts  # noqa: F401  (the in-process CLI fixture)

# where the 5-DOF robot reaches with the beam upright (theta = 90 deg needs the focus ~300 mm up)
LESION = Ellipsoid((20.0, -2.0, 300.0), (9.0, 6.5, 5.0), yaw_deg=25.0)
ORIGIN = (0.0, -20.0, 288.0)


@pytest.fixture(scope="session")
def breast():
    vol, truth = breast_volume(LESION, origin_mm=ORIGIN, seed=3)
    return vol, truth


def anchors_px(vol, lesion, k: int, n: int = 4, phase_deg: float = 10.0) -> np.ndarray:
    """n anchors on the true boundary of slice k, in the slice's pixels."""
    z = vol.origin[2] + k * vol.spacing[2]
    pts = lesion.boundary_points(z, n, phase_deg)
    return (np.c_[pts, np.ones(n)] @ vol.world_to_index().T)[:, :2]
