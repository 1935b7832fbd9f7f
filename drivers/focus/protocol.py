"""The focus-data protocol to the HIFU driver over a USB-UART: binary frames with a CRC.

A frame is ``STX | LEN | CMD | PAYLOAD | CRC16 | ETX``: STX = 0x02, LEN = the payload's length
(0-32), CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, big-endian) over LEN, CMD and PAYLOAD,
ETX = 0x03. Commands (host -> driver) and replies (driver -> host):

* ``SET_FOCUS`` 0x10, payload 3 x int16 big-endian: the electronic steering offset x, y, z in
  0.01 mm -> ``FOCUS`` 0x90 with the offset now applied (the read-back), or ``NAK``.
* ``GET_FOCUS`` 0x11 -> ``FOCUS`` 0x90.
* ``PING`` 0x12 -> ``PONG`` 0x92, payload 1 byte: status (bit 0 steering ready).
* ``NAK`` 0x15, payload 1 byte: 1 offset out of the steering range, 2 bad CRC or framing,
  3 unknown command, 4 bad length.
"""

from __future__ import annotations

import binascii
import struct

from drivers.errors import DeviceProtocolError

STX, ETX = 0x02, 0x03
SET_FOCUS, GET_FOCUS, PING = 0x10, 0x11, 0x12
FOCUS, PONG, NAK = 0x90, 0x92, 0x15
NAK_RANGE, NAK_CRC, NAK_UNKNOWN, NAK_LENGTH = 1, 2, 3, 4
NAK_TEXT = {
    NAK_RANGE: "offset out of the steering range",
    NAK_CRC: "bad CRC or framing",
    NAK_UNKNOWN: "unknown command",
    NAK_LENGTH: "bad length",
}
UNIT_MM = 0.01
MAX_PAYLOAD = 32


class ProtocolError(DeviceProtocolError, ValueError):
    """Bytes that are not a valid frame (also a ValueError: a codec's bad input)."""

    def __init__(self, message: str):
        super().__init__("", message)


def crc16(data: bytes) -> int:
    """The frame's CRC-16/CCITT-FALSE."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode(cmd: int, payload: bytes = b"") -> bytes:
    """One frame: STX, length, command, payload, CRC, ETX."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes > {MAX_PAYLOAD}")
    body = bytes([len(payload), cmd]) + payload
    return bytes([STX]) + body + struct.pack(">H", crc16(body)) + bytes([ETX])


def offsets_payload(offset_mm) -> bytes:
    """A SET_FOCUS / FOCUS payload: x, y, z as int16 in 0.01 mm."""
    raw = [int(round(v / UNIT_MM)) for v in offset_mm]
    if any(not -32768 <= r <= 32767 for r in raw):
        raise ValueError(f"offset {offset_mm!r} does not fit the protocol's int16 x 0.01 mm")
    return struct.pack(">hhh", *raw)


def offsets(payload: bytes) -> tuple[float, float, float]:
    """The offset (mm) in a FOCUS payload; ProtocolError unless it is 6 bytes."""
    if len(payload) != 6:
        raise ProtocolError(f"focus payload of {len(payload)} bytes, expected 6")
    return tuple(v * UNIT_MM for v in struct.unpack(">hhh", payload))


class Decoder:
    """Feed bytes, get (cmd, payload) frames; garbage before STX is skipped and counted, a
    frame with a bad CRC or ETX raises ProtocolError (the rest is kept)."""

    def __init__(self):
        self.buf = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        """Every whole frame in the bytes so far, as (command, payload)."""
        self.buf += data
        out: list[tuple[int, bytes]] = []
        while True:
            i = self.buf.find(bytes([STX]))
            if i < 0:
                self.skipped += len(self.buf)
                self.buf.clear()
                return out
            if i:
                self.skipped += i
                del self.buf[:i]
            if len(self.buf) < 2:
                return out
            n = self.buf[1]
            if n > MAX_PAYLOAD:
                del self.buf[:1]
                raise ProtocolError(f"frame length {n} > {MAX_PAYLOAD}")
            total = 1 + 2 + n + 2 + 1
            if len(self.buf) < total:
                return out
            frame = bytes(self.buf[:total])
            del self.buf[:total]
            body, crc, etx = frame[1 : 3 + n], frame[3 + n : 5 + n], frame[-1]
            if etx != ETX or struct.unpack(">H", crc)[0] != crc16(body):
                raise ProtocolError(f"bad frame {frame.hex()} (CRC or ETX)")
            out.append((body[1], body[2:]))
