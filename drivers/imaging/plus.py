"""PLUS sequence files (``.igs.mha`` MetaImage, ``.igs.nrrd`` NRRD): frames, timestamps, fields.

A sequence file is a 3-D image (width x height x frames) whose header also carries
per-frame fields ``Seq_FrameNNNN_<Name>``: ``Timestamp`` (s), 4x4 transforms (16 numbers,
row-major) with a ``<Name>Status`` (a frame whose status is not OK has no valid pose), and
any other values. Pixel data follow the header (``ElementDataFile = LOCAL``), raw or
zlib/gzip-compressed. Frames are stored in the orientation named by
``UltrasoundImageOrientation``; like PLUS we flip them to MF on load (first letter U: flip
left-right; second letter N: flip up-down).

Every problem raises :class:`~niuts_daemon.errors.FrameError` naming the file and, where it
applies, the frame.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.errors import FrameError

_SEQ = re.compile(r"^Seq_Frame(\d+)_(\w+)$")
_TYPES = {"MET_UCHAR": np.uint8, "uint8": np.uint8, "unsigned char": np.uint8, "uchar": np.uint8}


@dataclass
class Sequence:
    """A whole sequence in memory, frames already flipped to MF."""

    path: Path
    frames: np.ndarray  # (N, H, W) uint8
    timestamps: np.ndarray  # (N,) s
    spacing: tuple[float, float]
    orientation: str
    fields: dict[str, str]  # the non-frame header fields
    frame_fields: list[dict[str, str]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def transform(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(N x 4 x 4 matrices, N booleans valid) of a per-frame transform ``name``."""
        mats = np.full((len(self), 4, 4), np.nan)
        ok = np.zeros(len(self), dtype=bool)
        for i, ff in enumerate(self.frame_fields):
            if name not in ff:
                continue
            vals = ff[name].split()
            if len(vals) != 16:
                raise FrameError(str(self.path), f"transform {name} has {len(vals)} numbers, not 16", i)
            mats[i] = np.asarray(vals, dtype=float).reshape(4, 4)
            ok[i] = ff.get(name + "Status", "OK").strip() == "OK"
        return mats, ok

    def values(self, name: str) -> np.ndarray:
        """A per-frame scalar field as floats (NaN where missing)."""
        return np.array([float(ff[name].split()[0]) if name in ff else np.nan for ff in self.frame_fields])


def _split_header(data: bytes, path: Path) -> tuple[dict[str, str], int, str]:
    if data.startswith(b"NRRD"):
        end = data.find(b"\n\n")
        if end < 0:
            raise FrameError(str(path), "NRRD header has no end (no blank line)")
        text = data[:end].decode("latin-1")
        hdr: dict[str, str] = {}
        for line in text.splitlines()[1:]:
            if not line or line.startswith("#"):
                continue
            if ":=" in line:
                k, v = line.split(":=", 1)
            elif ":" in line:
                k, v = line.split(":", 1)
            else:
                raise FrameError(str(path), f"bad NRRD header line {line[:60]!r}")
            hdr[k.strip()] = v.strip()
        return hdr, end + 2, "nrrd"
    key = b"ElementDataFile"
    i = data.find(key)
    if i < 0:
        raise FrameError(str(path), "not a MetaImage or NRRD file (no ElementDataFile)")
    nl = data.find(b"\n", i)
    if nl < 0:
        raise FrameError(str(path), "header ends without pixel data")
    hdr = {}
    for line in data[: nl + 1].decode("latin-1").splitlines():
        if not line.strip():
            continue
        if "=" not in line:
            raise FrameError(str(path), f"bad MetaImage header line {line[:60]!r}")
        k, v = line.split("=", 1)
        hdr[k.strip()] = v.strip()
    if hdr.get("ElementDataFile") != "LOCAL":
        raise FrameError(str(path), f"ElementDataFile {hdr.get('ElementDataFile')!r}: only LOCAL data is supported")
    return hdr, nl + 1, "mha"


def _geometry(hdr: dict[str, str], kind: str, path: Path):
    try:
        if kind == "nrrd":
            sizes = [int(x) for x in hdr["sizes"].split()]
            dtype = _TYPES[hdr["type"]]
            enc = hdr.get("encoding", "raw")
            compressed = enc in ("gz", "gzip")
            if enc not in ("raw", "gz", "gzip"):
                raise FrameError(str(path), f"NRRD encoding {enc!r} not supported")
            orient = hdr.get("ultrasound image orientation", "MF")
            spacing = (1.0, 1.0)
            if "space directions" in hdr:
                dirs = re.findall(r"\(([^)]*)\)", hdr["space directions"])
                if len(dirs) >= 2:
                    su, sv = (float(np.linalg.norm([float(x) for x in d.split(",")])) for d in dirs[:2])
                    spacing = (su, sv)
        else:
            sizes = [int(x) for x in hdr["DimSize"].split()]
            dtype = _TYPES[hdr["ElementType"]]
            compressed = hdr.get("CompressedData", "False").lower() == "true"
            orient = hdr.get("UltrasoundImageOrientation", "MF")
            sp = [float(x) for x in hdr.get("ElementSpacing", "1 1 1").split()]
            spacing = (sp[0], sp[1])
            if int(hdr.get("ElementNumberOfChannels", "1")) != 1:
                raise FrameError(str(path), "only single-channel (grey) images are supported")
    except KeyError as exc:
        raise FrameError(str(path), f"header lacks {exc.args[0]!r} (or names an unsupported pixel type)") from exc
    except ValueError as exc:
        raise FrameError(str(path), f"bad header value: {exc}") from exc
    if len(sizes) == 2:
        sizes.append(1)
    if len(sizes) != 3 or min(sizes) < 1:
        raise FrameError(str(path), f"expected width height frames, got sizes {sizes}")
    return sizes, dtype, compressed, orient, spacing


def read_sequence(path: str | Path) -> Sequence:
    """Load a PLUS sequence file; raise FrameError naming the file (and frame) on any problem."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameError(str(path), f"cannot read: {exc.strerror}") from exc
    hdr, offset, kind = _split_header(data, path)
    (w, h, n), dtype, compressed, orient, spacing = _geometry(hdr, kind, path)
    frame_bytes = w * h * np.dtype(dtype).itemsize
    body = data[offset:]
    if compressed:
        d = zlib.decompressobj(zlib.MAX_WBITS | 32)  # zlib or gzip header
        try:
            raw = d.decompress(body, frame_bytes * n + 1)
        except zlib.error as exc:
            got = 0
            raise FrameError(str(path), f"corrupt compressed data: {exc}", got) from exc
    else:
        raw = body
    if len(raw) < frame_bytes * n:
        k = len(raw) // frame_bytes
        raise FrameError(
            str(path), f"truncated: {len(raw)} of {frame_bytes * n} pixel bytes; frame {k} of {n} is incomplete", k
        )
    frames = np.frombuffer(raw, dtype=dtype, count=w * h * n).reshape(n, h, w)
    frames = _to_mf(frames, orient, path)
    per_frame: list[dict[str, str]] = [dict() for _ in range(n)]
    plain: dict[str, str] = {}
    for k, v in hdr.items():
        m = _SEQ.match(k)
        if m:
            i = int(m.group(1))
            if i >= n:
                raise FrameError(str(path), f"header field {k} for a frame beyond the {n} frames", i)
            per_frame[i][m.group(2)] = v
        else:
            plain[k] = v
    ts = np.array([float(ff.get("Timestamp", "nan")) for ff in per_frame])
    return Sequence(path, np.ascontiguousarray(frames), ts, spacing, orient, plain, per_frame)


def _to_mf(frames: np.ndarray, orient: str, path: Path) -> np.ndarray:
    o = orient.strip().upper()
    if len(o) < 2 or o[0] not in "MU" or o[1] not in "FN":
        raise FrameError(str(path), f"unknown UltrasoundImageOrientation {orient!r}")
    if o[0] == "U":
        frames = frames[:, :, ::-1]
    if o[1] == "N":
        frames = frames[:, ::-1, :]
    return frames


def write_sequence(
    path: str | Path,
    frames: np.ndarray,
    timestamps,
    spacing=(1.0, 1.0),
    frame_fields: list[dict[str, str]] | None = None,
    compress: bool = True,
) -> None:
    """Write frames (N, H, W uint8, MF orientation) as a PLUS ``.igs.mha`` sequence."""
    frames = np.ascontiguousarray(frames, dtype=np.uint8)
    n, h, w = frames.shape
    body = frames.tobytes()
    if compress:
        body = zlib.compress(body, 6)
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        f"CompressedData = {compress}",
        f"CompressedDataSize = {len(body)}" if compress else None,
        "TransformMatrix = 1 0 0 0 1 0 0 0 1",
        "Offset = 0 0 0",
        f"ElementSpacing = {spacing[0]} {spacing[1]} 1",
        f"DimSize = {w} {h} {n}",
        "ElementType = MET_UCHAR",
        "UltrasoundImageOrientation = MF",
    ]
    for i in range(n):
        lines.append(f"Seq_Frame{i:04d}_Timestamp = {float(timestamps[i]):.6f}")
        for k, v in (frame_fields[i] if frame_fields else {}).items():
            lines.append(f"Seq_Frame{i:04d}_{k} = {v}")
    lines.append("ElementDataFile = LOCAL")
    Path(path).write_bytes(("\n".join(x for x in lines if x is not None) + "\n").encode("latin-1") + body)
