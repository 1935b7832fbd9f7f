"""Framing of the room <-> daemon socket: pure bytes in, messages out (no I/O here).

Every message is ``length:u32be | kind:u8 | payload``, length counting kind and payload.

* ``F`` frame (room -> daemon): ``<BIdHH3d`` = plane, seq, t_capture (CLOCK_MONOTONIC s),
  height, width, ground-truth target (base frame, mm), then height*width grey bytes.
* ``S`` status (room -> daemon), ``C`` command (daemon -> room), ``R`` reply (room -> daemon):
  UTF-8 JSON objects.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import DeviceProtocolError

_LEN = struct.Struct(">I")
_FRAME = struct.Struct("<BIdHH3d")
MAX_MESSAGE = 16 * 1024 * 1024
KINDS = frozenset(b"FSCR")


class WireError(DeviceProtocolError, ValueError):
    """The byte stream does not follow the framing (garbage, oversized, bad JSON)."""

    def __init__(self, message: str):
        super().__init__("", message)


@dataclass(frozen=True, slots=True)
class FrameMsg:
    """A decoded frame message; ``image`` is a read-only view of the received bytes."""

    plane: int
    seq: int
    t_capture: float
    image: np.ndarray
    truth_mm: tuple[float, float, float]


def encode_json(kind: bytes, obj: dict) -> bytes:
    """Frame a JSON message of kind S, C or R."""
    body = json.dumps(obj, separators=(",", ":")).encode()
    return _LEN.pack(len(body) + 1) + kind + body


def encode_frame(plane: int, seq: int, t_capture: float, image: np.ndarray, truth_mm) -> bytes:
    """Frame one grey image."""
    if image.dtype != np.uint8 or image.ndim != 2:
        raise WireError("frame image must be 2-D uint8")
    h, w = image.shape
    head = _FRAME.pack(plane, seq, t_capture, h, w, *truth_mm)
    return _LEN.pack(1 + len(head) + h * w) + b"F" + head + np.ascontiguousarray(image).tobytes()


#: a decoded message: a FrameMsg for kind "F", the JSON object for every other kind
Payload = FrameMsg | dict[str, Any]


def _decode(kind: int, body: bytes) -> tuple[str, Payload]:
    if kind == ord("F"):
        if len(body) < _FRAME.size:
            raise WireError("truncated frame header")
        plane, seq, t, h, w, tx, ty, tz = _FRAME.unpack_from(body)
        if len(body) != _FRAME.size + h * w:
            raise WireError(f"frame {seq}: {len(body) - _FRAME.size} pixel bytes for {w}x{h}")
        img = np.frombuffer(body, dtype=np.uint8, offset=_FRAME.size).reshape(h, w)
        return "F", FrameMsg(plane, seq, t, img, (tx, ty, tz))
    try:
        obj = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"bad JSON in {chr(kind)} message: {exc}") from exc
    if not isinstance(obj, dict):
        raise WireError(f"{chr(kind)} message is not a JSON object")
    return chr(kind), obj


class Decoder:
    """Incremental decoder: feed bytes, get complete messages as (kind, payload) tuples."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[str, Payload]]:
        """Every whole message in the bytes so far, as (kind, object); WireError on garbage."""
        self._buf += data
        out = []
        while len(self._buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self._buf)
            if n < 1 or n > MAX_MESSAGE:
                raise WireError(f"message length {n} out of range")
            if len(self._buf) < _LEN.size + n:
                break
            kind = self._buf[_LEN.size]
            if kind not in KINDS:
                raise WireError(f"unknown message kind {kind:#x}")
            body = bytes(self._buf[_LEN.size + 1 : _LEN.size + n])
            del self._buf[: _LEN.size + n]
            out.append(_decode(kind, body))
        return out


async def read_message(reader) -> tuple[str, Payload]:
    """Read exactly one message from an asyncio StreamReader (raises IncompleteReadError at EOF)."""
    (n,) = _LEN.unpack(await reader.readexactly(_LEN.size))
    if n < 1 or n > MAX_MESSAGE:
        raise WireError(f"message length {n} out of range")
    data = await reader.readexactly(n)
    if data[0] not in KINDS:
        raise WireError(f"unknown message kind {data[0]:#x}")
    return _decode(data[0], data[1:])
