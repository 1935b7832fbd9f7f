"""The reconstruction parameters of a PLUS device set, and the transform chain to the reference.

A PLUS device set (``PlusDeviceSet_*.xml``) holds fixed transforms in ``CoordinateDefinitions``
(``<Transform From="Image" To="Probe" Matrix="16 numbers"/>``) and the reconstruction in
``VolumeReconstruction``: ``OutputSpacing`` (required), ``OutputOrigin``/``OutputExtent``
(optional; otherwise the extent is fitted to the frames), ``ClipRectangleOrigin/Size`` (pixels),
``FanAnglesDeg``, ``FanOriginPixel``, ``FanRadiusStartPixel``/``StopPixel``, ``Interpolation``
(``NEAREST_NEIGHBOR`` | ``LINEAR``), ``CompoundingMode`` (``LATEST`` | ``MEAN`` | ``MAXIMUM``),
``FillHoles`` (``ON`` | ``OFF``), ``ImageCoordinateFrame`` / ``ReferenceCoordinateFrame``
(default ``Image`` / ``Reference``, as PLUS's VolumeReconstructor test runs it with
``--image-to-reference-transform=ImageToReference``), ``SkipInterval`` and
``PixelRejectionThreshold``. ``Optimization`` and ``NumberOfThreads`` are not read: the paste
always follows PLUS's FULL optimisation arithmetic (see :mod:`niuts_daemon.volume.paste`). The
deprecated names (``FanAngles``, ``FanOrigin``, ``FanDepth``,
``Compounding``/``Calculation``) are read as PLUS reads them.

:class:`TransformGraph` finds ``ImageToReference`` through any chain of fixed and per-frame
transforms (inverting edges as needed), as PLUS's transform repository does.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from niuts_daemon.errors import ConfigError

INTERPOLATIONS = ("NEAREST_NEIGHBOR", "LINEAR")
COMPOUNDINGS = ("LATEST", "MEAN", "MAXIMUM")


@dataclass(frozen=True)
class ReconParams:
    """Everything that shapes a reconstruction (pixels for the image side, mm for the volume)."""

    spacing: tuple[float, float, float]
    interpolation: str = "NEAREST_NEIGHBOR"
    compounding: str = "MEAN"
    clip_origin: tuple[int, int] = (0, 0)
    clip_size: tuple[int, int] = (0, 0)  # 0 = no clip rectangle (the whole frame)
    fan_angles_deg: tuple[float, float] = (0.0, 0.0)  # both 0 = no fan clipping
    fan_origin_px: tuple[float, float] = (0.0, 0.0)
    fan_radius_start_px: float = 0.0
    fan_radius_stop_px: float = 500.0
    fill_holes: bool = False
    origin: tuple[float, float, float] | None = None
    extent: tuple[int, int, int, int, int, int] | None = None
    image_frame: str = "Image"
    reference_frame: str = "Reference"
    skip_interval: int = 1
    pixel_rejection_threshold: float | None = None

    def __post_init__(self) -> None:
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"Interpolation {self.interpolation!r}: expected one of {', '.join(INTERPOLATIONS)}")
        if self.compounding not in COMPOUNDINGS:
            raise ValueError(f"CompoundingMode {self.compounding!r}: expected one of {', '.join(COMPOUNDINGS)}")
        if len(self.spacing) != 3 or min(self.spacing) <= 0:
            raise ValueError(f"OutputSpacing must be 3 positive numbers, got {self.spacing}")
        if self.skip_interval < 1:
            raise ValueError(f"SkipInterval must be >= 1, got {self.skip_interval}")

    @property
    def fan_clipping(self) -> bool:
        """Whether a fan (sector) mask applies, as PLUS decides it (either angle non-zero)."""
        return self.fan_angles_deg[0] != 0.0 or self.fan_angles_deg[1] != 0.0


@dataclass
class DeviceSet:
    """A parsed PLUS device set: the reconstruction parameters and the fixed transforms."""

    path: Path
    params: ReconParams
    transforms: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)


def _numbers(el: ET.Element, name: str, n: int, kind: type = float, path: Path | None = None) -> tuple | None:
    raw = el.get(name)
    if raw is None:
        return None
    try:
        vals = tuple(kind(float(v)) if kind is int else kind(v) for v in raw.split())
    except ValueError:
        raise ConfigError(str(path), [f"VolumeReconstruction {name}={raw!r} is not {n} numbers"]) from None
    if len(vals) != n:
        raise ConfigError(str(path), [f"VolumeReconstruction {name}={raw!r} has {len(vals)} numbers, expected {n}"])
    return vals


def read_device_set(path: str | Path) -> DeviceSet:
    """Parse a PLUS device set; raise ConfigError naming the file and the attribute on any problem."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read: {exc.strerror}"]) from None
    except ET.ParseError as exc:
        raise ConfigError(str(path), [f"not valid XML: {exc}"]) from None
    rec = root.find(".//VolumeReconstruction")
    if rec is None:
        raise ConfigError(str(path), ["no VolumeReconstruction element"])
    spacing = _numbers(rec, "OutputSpacing", 3, float, path)
    if spacing is None:
        raise ConfigError(str(path), ["VolumeReconstruction lacks the required OutputSpacing"])
    kw: dict = {"spacing": spacing}
    for attr, key, n, kind in (
        ("OutputOrigin", "origin", 3, float),
        ("OutputExtent", "extent", 6, int),
        ("ClipRectangleOrigin", "clip_origin", 2, int),
        ("ClipRectangleSize", "clip_size", 2, int),
        ("FanAngles", "fan_angles_deg", 2, float),  # deprecated name first, so the new one wins
        ("FanAnglesDeg", "fan_angles_deg", 2, float),
        ("FanOrigin", "fan_origin_px", 2, float),
        ("FanOriginPixel", "fan_origin_px", 2, float),
    ):
        v = _numbers(rec, attr, n, kind, path)
        if v is not None:
            kw[key] = v
    for attr, key in (
        ("FanDepth", "fan_radius_stop_px"),
        ("FanRadiusStartPixel", "fan_radius_start_px"),
        ("FanRadiusStopPixel", "fan_radius_stop_px"),
        ("PixelRejectionThreshold", "pixel_rejection_threshold"),
    ):
        v = _numbers(rec, attr, 1, float, path)
        if v is not None:
            kw[key] = v[0]
    if (v := _numbers(rec, "SkipInterval", 1, int, path)) is not None:
        kw["skip_interval"] = v[0]
    if rec.get("Interpolation"):
        kw["interpolation"] = rec.get("Interpolation", "").strip().upper()
    mode = rec.get("CompoundingMode")
    if mode:
        kw["compounding"] = mode.strip().upper()
    elif rec.get("Calculation", "").upper() == "MAXIMUM":
        kw["compounding"] = "MAXIMUM"
    elif rec.get("Compounding", "").upper() == "OFF":
        kw["compounding"] = "LATEST"
    if rec.get("FillHoles"):
        fh = rec.get("FillHoles", "").strip().upper()
        if fh not in ("ON", "OFF"):
            raise ConfigError(str(path), [f"VolumeReconstruction FillHoles={fh!r}: expected ON or OFF"])
        kw["fill_holes"] = fh == "ON"
    for attr, key in (("ImageCoordinateFrame", "image_frame"), ("ReferenceCoordinateFrame", "reference_frame")):
        if rec.get(attr):
            kw[key] = rec.get(attr)
    try:
        params = ReconParams(**kw)
    except ValueError as exc:
        raise ConfigError(str(path), [str(exc)]) from None
    transforms: dict[tuple[str, str], np.ndarray] = {}
    for t in root.iter("Transform"):
        src, dst, raw = t.get("From"), t.get("To"), t.get("Matrix")
        if not (src and dst and raw):
            raise ConfigError(str(path), ["a CoordinateDefinitions Transform lacks From, To or Matrix"])
        try:
            m = np.asarray([float(v) for v in raw.split()], dtype=float)
        except ValueError:
            raise ConfigError(str(path), [f"Transform {src}To{dst} Matrix is not numbers"]) from None
        if m.size != 16:
            raise ConfigError(str(path), [f"Transform {src}To{dst} Matrix has {m.size} numbers, not 16"])
        transforms[(src, dst)] = m.reshape(4, 4)
    return DeviceSet(path, params, transforms)


def split_transform_name(name: str) -> tuple[str, str] | None:
    """``"ProbeToTracker"`` -> ``("Probe", "Tracker")``; None if the name has no ``To``."""
    i = name.find("To", 1)
    while i > 0:
        if name[i + 2 : i + 3].isupper():
            return name[:i], name[i + 2 :]
        i = name.find("To", i + 1)
    return None


class TransformGraph:
    """Fixed plus per-frame transforms between named frames; any path between two frames."""

    def __init__(self, fixed: dict[tuple[str, str], np.ndarray]):
        self.fixed = dict(fixed)

    def find(self, src: str, dst: str, frame: dict[tuple[str, str], np.ndarray]) -> np.ndarray | None:
        """The 4x4 ``src``-to-``dst`` matrix through the fixed and this frame's transforms, or None."""
        edges: dict[str, list[tuple[str, np.ndarray]]] = {}
        for (a, b), m in {**self.fixed, **frame}.items():
            edges.setdefault(a, []).append((b, m))
            edges.setdefault(b, []).append((a, np.linalg.inv(m)))
        if src == dst:
            return np.eye(4)
        seen = {src: np.eye(4)}
        todo = deque([src])
        while todo:
            node = todo.popleft()
            for nxt, m in edges.get(node, []):
                if nxt in seen:
                    continue
                seen[nxt] = m @ seen[node]  # src -> node -> nxt
                if nxt == dst:
                    return seen[nxt]
                todo.append(nxt)
        return None
