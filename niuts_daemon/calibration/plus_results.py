"""PLUS's probe-calibration result file (``*.Calibration.results.xml``, fCal): the reference we compare to.

It holds PLUS's ``ImageToProbe`` matrix, its reprojection error statistics, and per frame of the
validation and calibration sequences the segmented wire points (px, MF image) in wire order.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from niuts_daemon.calibration.phantom import CalibrationError


@dataclass
class PlusResults:
    """PLUS's calibration result: matrix, error statistics, segmented points per frame index."""

    image_to_probe: np.ndarray
    validation_3d_mm: tuple[float, float]
    calibration_3d_mm: tuple[float, float]
    validation_points: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> (n_wires, 2)
    calibration_points: dict[int, np.ndarray] = field(default_factory=dict)
    wire_names: list[str] = field(default_factory=list)


def _points(section: ET.Element | None, names: list[str]) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    if section is None:
        return out
    for fr in section.findall("Frame"):
        if fr.get("SegmentationStatus") != "OK":
            continue
        pts = fr.findall("./SegmentedPoints/Point")
        if not names:
            names.extend(p.get("WireName") or "" for p in pts)
        out[int(fr.get("Index", "-1"))] = np.array([[float(v) for v in p.get("Position", "").split()[:2]] for p in pts])
    return out


def read_plus_results(path: str | Path) -> PlusResults:
    """Read a PLUS ProbeCalibrationResult XML file."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise CalibrationError(f"{path}: cannot read PLUS results: {exc}") from None
    t = root.find("./CalibrationResults/Transform")
    st = root.find("./ErrorReport/ReprojectionError3DStatistics")
    if t is None or st is None:
        raise CalibrationError(f"{path}: no CalibrationResults/Transform or ReprojectionError3DStatistics")
    m = np.array([float(v) for v in (t.get("Matrix") or "").split()])
    if m.size != 16:
        raise CalibrationError(f"{path}: ImageToProbe matrix has {m.size} numbers, not 16")
    names: list[str] = []
    return PlusResults(
        image_to_probe=m.reshape(4, 4),
        validation_3d_mm=(float(st.get("ValidationMeanMm", "nan")), float(st.get("ValidationStdDevMm", "nan"))),
        calibration_3d_mm=(float(st.get("CalibrationMeanMm", "nan")), float(st.get("CalibrationStdDevMm", "nan"))),
        validation_points=_points(root.find("./ErrorReport/ValidationData"), names),
        calibration_points=_points(root.find("./ErrorReport/CalibrationData"), names),
        wire_names=names,
    )
