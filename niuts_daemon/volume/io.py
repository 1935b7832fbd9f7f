"""Volumes on disk: MetaImage (``.mha``) and NRRD (``.nrrd``), both opened by 3D Slicer with
the right geometry.

A :class:`Volume` is voxels (z, y, x), the position of voxel (0, 0, 0) in mm, the spacing in
mm and a 3x3 direction matrix (columns: the voxel axes in the volume's frame). The frame is
PLUS's reference (or the robot base): written as MetaImage ``AnatomicalOrientation = RAI`` and
NRRD ``space: left-posterior-superior``, which are the same convention (ITK's LPS), so Slicer
places the volume where PLUS and we computed it.

NRRD goes through pynrrd: it writes and reads the header fields Slicer relies on
(``space directions``, ``space origin``, ``kinds``) and gzip encoding correctly, which is a
format's worth of details we would otherwise write and test ourselves.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from niuts_daemon.errors import FrameError

_MET = {"MET_UCHAR": np.uint8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16, "MET_FLOAT": np.float32}
_MET_OF = {np.dtype(v): k for k, v in _MET.items()}


@dataclass
class Volume:
    """Voxels (z, y, x) with their geometry (mm)."""

    data: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))

    def index_to_world(self) -> np.ndarray:
        """4x4 matrix from voxel index (i, j, k) = (x, y, z) to mm."""
        m = np.eye(4)
        m[:3, :3] = np.asarray(self.direction) * np.asarray(self.spacing)[None, :]
        m[:3, 3] = self.origin
        return m

    def world_to_index(self) -> np.ndarray:
        """4x4 matrix from mm to (fractional) voxel index (x, y, z)."""
        return np.linalg.inv(self.index_to_world())


def write_volume(path: str | Path, vol: Volume, compress: bool = True) -> None:
    """Write ``.mha`` or ``.nrrd`` (by the name's suffix); anything else is a clear error."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".mha":
        _write_mha(path, vol, compress)
    elif suffix == ".nrrd":
        _write_nrrd(path, vol, compress)
    else:
        raise ValueError(f"{path}: volume files must end in .mha or .nrrd, not {suffix or 'nothing'!r}")


def read_volume(path: str | Path) -> Volume:
    """Read a ``.mha`` or ``.nrrd`` volume; raise FrameError naming the file on a problem."""
    path = Path(path)
    if path.suffix.lower() == ".nrrd":
        return _read_nrrd(path)
    return _read_mha(path)


def _write_mha(path: Path, vol: Volume, compress: bool) -> None:
    data = np.ascontiguousarray(vol.data)
    if data.dtype not in _MET_OF:
        raise ValueError(f"{path}: cannot write voxels of type {data.dtype}")
    body = data.tobytes()
    if compress:
        body = zlib.compress(body, 6)
    nz, ny, nx = data.shape
    d = np.asarray(vol.direction, dtype=float)
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        "AnatomicalOrientation = RAI",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        f"CompressedData = {compress}",
        f"CompressedDataSize = {len(body)}" if compress else None,
        "TransformMatrix = " + " ".join(f"{v:.9g}" for v in d.T.reshape(-1)),
        "Offset = " + " ".join(f"{v:.9g}" for v in vol.origin),
        "CenterOfRotation = 0 0 0",
        "ElementSpacing = " + " ".join(f"{v:.9g}" for v in vol.spacing),
        f"DimSize = {nx} {ny} {nz}",
        "ElementNumberOfChannels = 1",
        f"ElementType = {_MET_OF[data.dtype]}",
        "ElementDataFile = LOCAL",
    ]
    path.write_bytes(("\n".join(x for x in lines if x is not None) + "\n").encode("latin-1") + body)


def _read_mha(path: Path) -> Volume:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FrameError(str(path), f"cannot read: {exc.strerror}") from None
    i = raw.find(b"ElementDataFile")
    nl = raw.find(b"\n", i)
    if i < 0 or nl < 0:
        raise FrameError(str(path), "not a MetaImage file (no ElementDataFile line)")
    hdr = {}
    for line in raw[: nl + 1].decode("latin-1").splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            hdr[k.strip()] = v.strip()
    try:
        nx, ny, nz = (int(v) for v in hdr["DimSize"].split()[:3])
        dtype = _MET[hdr["ElementType"]]
        spacing = np.array([float(v) for v in hdr.get("ElementSpacing", "1 1 1").split()[:3]])
        origin = np.array([float(v) for v in hdr.get("Offset", hdr.get("Origin", "0 0 0")).split()[:3]])
        tm = np.array([float(v) for v in hdr.get("TransformMatrix", "1 0 0 0 1 0 0 0 1").split()]).reshape(3, 3).T
    except (KeyError, ValueError) as exc:
        raise FrameError(str(path), f"bad or missing MetaImage header field: {exc}") from None
    body = raw[nl + 1 :]
    if hdr.get("CompressedData", "False").lower() == "true":
        body = zlib.decompress(body)
    n = nx * ny * nz
    if len(body) < n * np.dtype(dtype).itemsize:
        raise FrameError(str(path), f"truncated: {len(body)} bytes for {nx}x{ny}x{nz} voxels")
    data = np.frombuffer(body, dtype=dtype, count=n).reshape(nz, ny, nx).copy()
    return Volume(data, origin, spacing, tm)


def _write_nrrd(path: Path, vol: Volume, compress: bool) -> None:
    import nrrd

    header = {
        "space": "left-posterior-superior",
        "space directions": (np.asarray(vol.direction, dtype=float) * np.asarray(vol.spacing)[None, :]).T,
        "space origin": np.asarray(vol.origin, dtype=float),
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip" if compress else "raw",
    }
    # pynrrd takes (x, y, z) with index_order='F'; our arrays are (z, y, x) C-ordered
    nrrd.write(str(path), np.ascontiguousarray(vol.data).transpose(2, 1, 0), header, index_order="F")


def _read_nrrd(path: Path) -> Volume:
    import nrrd

    try:
        data, hdr = nrrd.read(str(path), index_order="F")
    except (OSError, nrrd.NRRDError) as exc:
        raise FrameError(str(path), f"cannot read NRRD: {exc}") from None
    dirs = np.asarray(hdr.get("space directions", np.eye(3)), dtype=float)
    spacing = np.linalg.norm(dirs, axis=1)
    direction = (dirs / spacing[:, None]).T
    origin = np.asarray(hdr.get("space origin", np.zeros(3)), dtype=float)
    return Volume(np.ascontiguousarray(data.transpose(2, 1, 0)), origin, spacing, direction)
