"""The N-wire phantom: its definition read from a PLUS device-set XML, and the N geometry.

A PLUS device set (``PlusDeviceSet_*.xml``) holds, for fCal:

* ``PhantomDefinition/Geometry/Pattern[@Type="NWire"]``: three wires each (``EndPointFront``,
  ``EndPointBack``, mm, phantom frame). Wires 1 and 3 are the parallel sides of the N, wire 2
  the diagonal.
* ``CoordinateDefinitions/Transform[@From="Phantom"][@To="Reference"]``: the phantom's pose on
  its tracked reference (from the landmark registration).
* ``Segmentation``: the segmentation parameters (approximate spacing, clip rectangle,
  tolerances). We read the ones our own segmentation uses, with PLUS's defaults where absent.

The middle wire's point (breast paper eq. 5-7 need it in the probe frame): an image plane cuts
the N in three collinear points P1, P2, P3. Wires 1 and 3 are parallel, so the triangles
P2-P1-W12 and P2-P3-W32 are similar (W12, W32: where the diagonal's line meets the lines of
wires 1 and 3) and ``|P1P2| / |P1P3| = |W12 P2| / |W12 W32|``. The ratio measured in the image
therefore places P2 on the diagonal, in mm, without knowing the image's scale.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from niuts_daemon.errors import NiutsError


class CalibrationError(NiutsError):
    """A calibration input is missing, malformed or does not allow a calibration; the message says which."""


@dataclass(frozen=True)
class Wire:
    """One wire: its name and end points (mm, phantom frame)."""

    name: str
    front: np.ndarray
    back: np.ndarray


@dataclass(frozen=True)
class NWire:
    """One N: wires 1 and 3 parallel, wire 2 the diagonal; ``w12``/``w32`` where the diagonal's line meets them."""

    wires: tuple[Wire, Wire, Wire]
    w12: np.ndarray
    w32: np.ndarray

    @property
    def side_distance_mm(self) -> float:
        """Distance between the two parallel wires (the shortest cut across the N)."""
        w1, _, w3 = self.wires
        return _line_distance(w1.front, w1.back, w3.front)

    def alpha_range(self) -> tuple[float, float]:
        """The range of |P1P2|/|P1P3| over the diagonal's length (where a cut inside the phantom can fall)."""
        d = self.w32 - self.w12
        n2 = float(d @ d)
        ts = [float((p - self.w12) @ d) / n2 for p in (self.wires[1].front, self.wires[1].back)]
        return min(ts), max(ts)

    def middle_point(self, alpha: float) -> np.ndarray:
        """The middle wire's point (phantom frame, mm) for the measured ratio alpha = |P1P2|/|P1P3|."""
        return self.w12 + alpha * (self.w32 - self.w12)


@dataclass(frozen=True)
class SegmentationParams:
    """Segmentation parameters from the device set's ``Segmentation`` element (PLUS's names, PLUS's defaults)."""

    approximate_spacing_mm: float = 0.078
    opening_circle_radius_mm: float = 0.27
    opening_bar_size_mm: float = 2.0
    clip_origin: tuple[int, int] = (27, 27)
    clip_size: tuple[int, int] = (766, 562)
    threshold_image_percent: float = 10.0
    collinear_max_distance_mm: float = 0.6
    max_line_pair_distance_error_percent: float = 10.0
    angle_tolerance_deg: float = 10.0
    max_angle_difference_deg: float = 10.0
    min_theta_deg: float = -70.0
    max_theta_deg: float = 70.0
    max_candidates: int = 20


@dataclass(frozen=True)
class Phantom:
    """An N-wire phantom with its registration and the segmentation parameters for images of it."""

    nwires: tuple[NWire, ...]
    phantom_to_reference: np.ndarray
    segmentation: SegmentationParams
    source: Path | None = None

    def pattern_spacing_mm(self) -> list[float]:
        """Distance between consecutive N planes (mm), in the order of the definition."""
        out = []
        for a, b in zip(self.nwires, self.nwires[1:], strict=False):
            out.append(_plane_distance(a, b))
        return out


def _line_distance(a0: np.ndarray, a1: np.ndarray, p: np.ndarray) -> float:
    d = (a1 - a0) / np.linalg.norm(a1 - a0)
    v = p - a0
    return float(np.linalg.norm(v - (v @ d) * d))


def _plane_distance(a: NWire, b: NWire) -> float:
    w1, w2, _ = a.wires
    n = np.cross(w1.back - w1.front, w2.front - w1.front)
    n /= np.linalg.norm(n)
    return float(abs((b.wires[0].front - w1.front) @ n))


def line_intersection(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """The point nearest both lines p0-p1 and q0-q1 (their intersection when coplanar)."""
    d1, d2 = p1 - p0, q1 - q0
    a = np.array([[d1 @ d1, -(d1 @ d2)], [d1 @ d2, -(d2 @ d2)]])
    r = np.array([(q0 - p0) @ d1, (q0 - p0) @ d2])
    if abs(np.linalg.det(a)) < 1e-12 * max(1.0, float(d1 @ d1) * float(d2 @ d2)):
        raise CalibrationError("N-wire: the diagonal is parallel to a side wire; it cannot form an N")
    s, t = np.linalg.solve(a, r)
    return 0.5 * ((p0 + s * d1) + (q0 + t * d2))


def make_nwire(wires: tuple[Wire, Wire, Wire]) -> NWire:
    """An N from its three wires (1 and 3 parallel, 2 the diagonal), checked."""
    w1, w2, w3 = wires
    u1 = (w1.back - w1.front) / np.linalg.norm(w1.back - w1.front)
    u3 = (w3.back - w3.front) / np.linalg.norm(w3.back - w3.front)
    if abs(abs(float(u1 @ u3)) - 1.0) > 1e-3:
        raise CalibrationError(f"N-wire {w1.name}/{w2.name}/{w3.name}: wires 1 and 3 are not parallel")
    w12 = line_intersection(w1.front, w1.back, w2.front, w2.back)
    w32 = line_intersection(w3.front, w3.back, w2.front, w2.back)
    return NWire((w1, w2, w3), w12, w32)


def _vec(text: str | None, n: int, what: str, path: Path) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (text or "").split()])
    except ValueError:
        raise CalibrationError(f"{path}: {what}: not numbers: {text!r}") from None
    if v.size != n:
        raise CalibrationError(f"{path}: {what}: expected {n} numbers, got {v.size}")
    return v


def read_phantom(path: str | Path) -> Phantom:
    """Read the N-wire phantom, its PhantomToReference and the segmentation parameters from a PLUS device set."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc.strerror}") from None
    except ET.ParseError as exc:
        raise CalibrationError(f"{path}: not valid XML: {exc}") from None
    geometry = root.find("./PhantomDefinition/Geometry")
    if geometry is None:
        raise CalibrationError(f"{path}: no PhantomDefinition/Geometry element")
    nwires = []
    for k, pat in enumerate(geometry.findall("Pattern")):
        if (pat.get("Type") or "").lower() != "nwire":
            continue
        ws: list[Wire] = []
        for w in pat.findall("Wire"):
            name = w.get("Name") or f"pattern{k + 1}-wire{len(ws) + 1}"
            ws.append(
                Wire(
                    name,
                    _vec(w.get("EndPointFront"), 3, f"wire {name} EndPointFront", path),
                    _vec(w.get("EndPointBack"), 3, f"wire {name} EndPointBack", path),
                )
            )
        if len(ws) != 3:
            raise CalibrationError(f"{path}: NWire pattern {k + 1} has {len(ws)} wires, not 3")
        nwires.append(make_nwire((ws[0], ws[1], ws[2])))
    if not nwires:
        raise CalibrationError(f"{path}: the phantom definition has no NWire pattern")
    p2r = None
    for t in root.findall("./CoordinateDefinitions/Transform"):
        if t.get("From") == "Phantom" and t.get("To") == "Reference":
            p2r = _vec(t.get("Matrix"), 16, "PhantomToReference Matrix", path).reshape(4, 4)
    if p2r is None:
        raise CalibrationError(f"{path}: no CoordinateDefinitions/Transform From=Phantom To=Reference")
    return Phantom(tuple(nwires), p2r, _segmentation_params(root.find("Segmentation"), path), path)


def _segmentation_params(el: ET.Element | None, path: Path) -> SegmentationParams:
    d = SegmentationParams()
    if el is None:
        return d

    def num(key: str, default: float) -> float:
        v = el.get(key)
        if v is None:
            return default
        try:
            return float(v)
        except ValueError:
            raise CalibrationError(f"{path}: Segmentation {key}: not a number: {v!r}") from None

    def pair(key: str, default: tuple[int, int]) -> tuple[int, int]:
        v = el.get(key)
        if v is None:
            return default
        a = _vec(v, 2, f"Segmentation {key}", path)
        return int(a[0]), int(a[1])

    return SegmentationParams(
        approximate_spacing_mm=num("ApproximateSpacingMmPerPixel", d.approximate_spacing_mm),
        opening_circle_radius_mm=num("MorphologicalOpeningCircleRadiusMm", d.opening_circle_radius_mm),
        opening_bar_size_mm=num("MorphologicalOpeningBarSizeMm", d.opening_bar_size_mm),
        clip_origin=pair("ClipRectangleOrigin", d.clip_origin),
        clip_size=pair("ClipRectangleSize", d.clip_size),
        threshold_image_percent=num("ThresholdImagePercent", d.threshold_image_percent),
        collinear_max_distance_mm=num("CollinearPointsMaxDistanceFromLineMm", d.collinear_max_distance_mm),
        max_line_pair_distance_error_percent=num(
            "MaxLinePairDistanceErrorPercent", d.max_line_pair_distance_error_percent
        ),
        angle_tolerance_deg=num("AngleToleranceDegrees", d.angle_tolerance_deg),
        max_angle_difference_deg=num("MaxAngleDifferenceDegrees", d.max_angle_difference_deg),
        min_theta_deg=num("MinThetaDegrees", d.min_theta_deg),
        max_theta_deg=num("MaxThetaDegrees", d.max_theta_deg),
        max_candidates=int(num("NumberOfMaximumFiducialPointCandidates", d.max_candidates)),
    )
