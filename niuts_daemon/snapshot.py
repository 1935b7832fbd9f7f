"""The live snapshot: what the operator's views (3D Slicer over OpenIGTLink, the browser page)
show of the latest cycle, published by the service after each cycle into a shared-memory board
that the views' own processes read.

Why a board and processes, not a queue and threads: a pure-Python thread beside the event loop
holds the GIL and adds milliseconds of lateness to the cycle (MEASURED.md: 5 ms median), and a
pipe or a socket can block its writer when its reader is slow. Publishing is two memcpys of the
images and one small JSON document into an mmap'd file on tmpfs; it never waits. The readers
take the newest snapshot when they get to it, so a slow view drops snapshots, never delays the
cycle.

The board is a seqlock: the writer makes the sequence odd, writes, makes it even; a reader that
sees an odd sequence, or a different one after its copy, reads again. Layout::

    0    magic "NIUTSLV1", seq u64, meta_len u32, n_images u32
    64   per image: height u32, width u32 (0, 0: no image this time)   (MAX_IMAGES of them)
    128  meta: UTF-8 JSON, at most META_MAX bytes
    ...  images, each at its fixed offset, height x width bytes (uint8 grey)
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import time
from pathlib import Path

import numpy as np

MAGIC = b"NIUTSLV1"
HEAD = struct.Struct("<8sQII")
DIMS = struct.Struct("<II")
MAX_IMAGES = 4
META_AT = 128
META_MAX = 256 * 1024


class Board:
    """The shared-memory board: created by the service (``create=True``), opened by the views."""

    def __init__(self, path: str | Path, shapes: list[tuple[int, int]] | None = None, create: bool = False):
        self.path = Path(path)
        if create:
            if shapes is None or len(shapes) > MAX_IMAGES:
                raise ValueError(f"a board holds 1 to {MAX_IMAGES} images, got {shapes!r}")
            self.shapes = [(int(h), int(w)) for h, w in shapes]
            size = META_AT + META_MAX + sum(h * w for h, w in self.shapes)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o640)
            try:
                os.ftruncate(fd, size)
                self._mm = mmap.mmap(fd, size)
            finally:
                os.close(fd)
            for i, (h, w) in enumerate(self.shapes):
                DIMS.pack_into(self._mm, 64 + 8 * i, h, w)
            HEAD.pack_into(self._mm, 0, MAGIC, 0, 0, len(self.shapes))
        else:
            fd = os.open(self.path, os.O_RDONLY)
            try:
                self._mm = mmap.mmap(fd, 0, prot=mmap.PROT_READ)
            finally:
                os.close(fd)
            magic, _, _, n = HEAD.unpack_from(self._mm, 0)
            if magic != MAGIC:
                raise ValueError(f"{self.path}: not a NIUTS live board")
            self.shapes = [DIMS.unpack_from(self._mm, 64 + 8 * i) for i in range(n)]
        self._offsets = []
        at = META_AT + META_MAX
        for h, w in self.shapes:
            self._offsets.append(at)
            at += h * w
        self._seq = 0
        self._last_read = 0

    # -- the service's side: never waits --------------------------------------------------
    def publish(self, meta: dict, images: list[np.ndarray | None]) -> None:
        """Write one snapshot. An image of another shape than the board's is left out (its
        slot says 0 x 0 for this snapshot); a document over META_MAX is cut to its header."""
        try:  # the service builds plain, finite values: cleaning them every cycle would cost 3x the rest
            data = json.dumps(meta, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError):
            data = json.dumps(clean(meta), separators=(",", ":"), allow_nan=False).encode()
        if len(data) > META_MAX:
            data = json.dumps({"seq": meta.get("seq"), "error": "snapshot too large"}).encode()
        mm = self._mm
        self._seq += 1
        HEAD.pack_into(mm, 0, MAGIC, 2 * self._seq - 1, 0, len(self.shapes))  # odd: being written
        mm[META_AT : META_AT + len(data)] = data
        for i, (h, w) in enumerate(self.shapes):
            img = images[i] if i < len(images) else None
            ok = img is not None and img.dtype == np.uint8 and img.shape == (h, w)
            DIMS.pack_into(mm, 64 + 8 * i, h if ok else 0, w if ok else 0)
            if ok:
                at = self._offsets[i]
                mm[at : at + h * w] = np.ascontiguousarray(img).data.cast("B")
        HEAD.pack_into(mm, 0, MAGIC, 2 * self._seq, len(data), len(self.shapes))

    # -- the views' side ------------------------------------------------------------------
    def read(self, tries: int = 20) -> tuple[dict, list[np.ndarray | None]] | None:
        """The newest snapshot not read before, as (meta, images), or None when there is none."""
        mm = self._mm
        for _ in range(tries):
            _, s1, n, _ = HEAD.unpack_from(mm, 0)
            if s1 == self._last_read or s1 == 0:
                return None
            if s1 % 2:
                time.sleep(0.0002)
                continue
            data = bytes(mm[META_AT : META_AT + n])
            images: list[np.ndarray | None] = []
            for i, (h, w) in enumerate(self.shapes):
                dh, dw = DIMS.unpack_from(mm, 64 + 8 * i)
                at = self._offsets[i]
                images.append(
                    np.frombuffer(mm[at : at + h * w], dtype=np.uint8).reshape(h, w).copy() if dh and dw else None
                )
            _, s2, _, _ = HEAD.unpack_from(mm, 0)
            if s1 == s2:
                self._last_read = s1
                return json.loads(data), images
        return None

    def close(self, unlink: bool = False) -> None:
        """Unmap (and, for the service, remove the file). Safe to call twice."""
        try:
            self._mm.close()
        except (BufferError, ValueError):
            pass
        if unlink:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass


def clean(x):
    """Plain JSON values: numpy arrays as lists, numpy scalars as Python ones, NaN and inf as
    None (a browser's JSON.parse rejects NaN), anything else unknown as its string."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


def finite(x) -> float | None:
    """A float for JSON, or None for a missing, NaN or infinite value."""
    if x is None:
        return None
    x = float(x)
    return round(x, 5) if np.isfinite(x) else None


__all__ = ["Board", "clean", "finite"]
