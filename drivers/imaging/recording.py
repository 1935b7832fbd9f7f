"""Recordings as frame iterators: video files, folders of PNG/TIFF frames, PLUS sequences.

:func:`open_recording` picks the reader from the path. Every reader yields
``(index, t_s, grey_uint8_image)`` in order; ``t_s`` comes from the recording (PLUS
timestamps, the video's own frame times, or index / fps for a folder). Errors name the file
and the frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from drivers.errors import FrameError
from drivers.imaging.plus import Sequence, read_sequence

IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
PLUS_SUFFIXES = (".mha", ".nrrd")


def to_grey(img: np.ndarray, where: str, index: int) -> np.ndarray:
    """8-bit grey from whatever OpenCV decoded (grey, BGR, BGRA, 16-bit)."""
    if img is None:
        raise FrameError(where, "cannot decode frame", index)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise FrameError(where, f"unsupported pixel type {img.dtype}", index)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    return np.ascontiguousarray(img)


@dataclass
class Recording:
    """An opened recording. ``frames()`` may be iterated once per call."""

    path: Path
    kind: str  # "plus", "video", "folder"
    length: int | None
    fps: float | None
    spacing: tuple[float, float] | None
    _reader: Callable[[], Iterator[tuple[int, float, np.ndarray]]] | None = None
    #: the PLUS sequence itself (``kind == "plus"`` only)
    sequence: Sequence | None = field(default=None, repr=False, compare=False)

    def frames(self) -> Iterator[tuple[int, float, np.ndarray]]:
        """(index, t_s, grey image) of every frame, from the start."""
        if self._reader is None:  # every open_recording() kind gives one
            raise TypeError(f"recording {self.path} was made without a frame reader")
        return self._reader()


def _plus(path: Path) -> Recording:
    seq = read_sequence(path)
    ts = seq.timestamps
    if np.any(~np.isfinite(ts)):
        ts = np.arange(len(seq)) * 0.1
    fps = float(1.0 / np.median(np.diff(ts))) if len(seq) > 1 and np.median(np.diff(ts)) > 0 else None

    def it():
        for i in range(len(seq)):
            yield i, float(ts[i] - ts[0]), seq.frames[i]

    rec = Recording(path, "plus", len(seq), fps, seq.spacing, it)
    rec.sequence = seq
    return rec


def _session(path: Path, plane: str | None) -> Recording:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            names = [n for n in f.get("frames", {}) if not n.endswith(("_seq", "_t"))]
            if plane is None and len(names) == 1:
                plane = names[0]
            if plane not in names:
                raise FrameError(str(path), f"no frames of plane {plane!r} in this session (it has {names})")
            ts = f["frames"][f"{plane}_t"][()]
    except OSError as exc:
        raise FrameError(str(path), f"not a readable HDF5 session recording: {exc}") from exc
    fps = float(1.0 / np.median(np.diff(ts))) if len(ts) > 1 and np.median(np.diff(ts)) > 0 else None

    def it():
        with h5py.File(path, "r") as f:
            d, dt = f["frames"][plane], f["frames"][f"{plane}_t"][()]
            for i in range(d.shape[0]):
                yield i, float(dt[i] - dt[0]), np.asarray(d[i])

    return Recording(path, "session", len(ts), fps, None, it)


def _folder(path: Path, fps: float) -> Recording:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FrameError(str(path), f"no {'/'.join(IMAGE_SUFFIXES)} frames in the folder")

    def it():
        for i, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise FrameError(str(f), "unreadable or corrupt image", i)
            yield i, i / fps, to_grey(img, str(f), i)

    return Recording(path, "folder", len(files), fps, None, it)


def _video(path: Path) -> Recording:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise FrameError(str(path), "OpenCV cannot open this video")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
    cap.release()

    def it():
        c = cv2.VideoCapture(str(path))
        try:
            i = 0
            while True:
                ok, img = c.read()
                if not ok:
                    if n is not None and i < n:
                        raise FrameError(str(path), f"video ends early: frame {i} of {n} unreadable", i)
                    return
                t = i / fps if fps else c.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                yield i, t, to_grey(img, str(path), i)
                i += 1
        finally:
            c.release()

    return Recording(path, "video", n, fps, None, it)


def open_recording(path: str | Path, fps: float = 30.0, plane: str | None = None) -> Recording:
    """Open a video file, a folder of PNG/TIFF frames, a PLUS sequence (.mha / .nrrd), or one
    plane of a session recording (.h5, ``niuts ctl record``)."""
    p = Path(path)
    if not p.exists():
        raise FrameError(str(p), "no such file or folder")
    if p.suffix.lower() in (".h5", ".hdf5"):
        return _session(p, plane)
    if p.is_dir():
        return _folder(p, fps)
    if p.suffix.lower() in PLUS_SUFFIXES:
        return _plus(p)
    return _video(p)
