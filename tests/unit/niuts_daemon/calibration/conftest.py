"""Fixtures: the PLUS fCal phantom and a synthetic calibration with a known ImageToProbe."""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.calibration import synthetic
from niuts_daemon.calibration.phantom import read_phantom
from tests.paths import REPO

PLUS = REPO.parent / "shared" / "data" / "plus"
DEVICESET = PLUS / "ConfigFiles" / "Testing" / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"
CAL = PLUS / "TestImages" / "fCal_Test_Calibration_3NWires.igs.mha"
VAL = PLUS / "TestImages" / "fCal_Test_Validation_3NWires.igs.mha"
RESULTS = PLUS / "TestImages" / "FreehandCalibration3NWires.results.xml"
needs_plus = pytest.mark.skipif(not (DEVICESET.exists() and CAL.exists()), reason="shared PLUS data not present")


def known_image_to_probe() -> np.ndarray:
    """A rotation times per-axis pixel sizes (mm/px) plus an offset: the answer the synthetic scans encode."""
    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    m = np.eye(4)
    m[:3, :3] = synthetic._rodrigues(axis, 0.7) * np.array([0.078, 0.074, 0.076])
    m[:3, 3] = [10.0, 40.0, -5.0]
    return m


@pytest.fixture(scope="session")
def phantom():
    if not DEVICESET.exists():
        pytest.skip("shared PLUS data not present")
    return read_phantom(DEVICESET)
