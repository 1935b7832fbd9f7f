"""A simulated HIFU driver's focus input on a pseudo-terminal: the protocol of
:mod:`drivers.focus.protocol`, a steering range, and fault knobs (:attr:`mode`: ``"ok"``,
``"silent"``, ``"garbage"``, ``"bad_crc"``, ``"slow"``)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from drivers.focus import protocol as P
from simroom.devices.pty import PtyDevice


class SimFocusUart(PtyDevice):
    """The HIFU driver's focus input: answers the focus protocol on :attr:`path`."""

    def __init__(self, range_mm: float = 5.0):
        super().__init__()
        self.range_mm = range_mm
        self.offset = (0.0, 0.0, 0.0)
        self.mode = "ok"
        self.slow_s = 0.3
        self.received: list[tuple[int, bytes]] = []

    def _workers(self) -> list[tuple[str, Callable[[], None]]]:
        return [("sim-focus-uart", self._serve)]

    def _reply(self, cmd: int, payload: bytes) -> bytes:
        if cmd == P.SET_FOCUS:
            if len(payload) != 6:
                return P.encode(P.NAK, bytes([P.NAK_LENGTH]))
            off = P.offsets(payload)
            if any(abs(v) > self.range_mm for v in off):
                return P.encode(P.NAK, bytes([P.NAK_RANGE]))
            self.offset = off
            return P.encode(P.FOCUS, P.offsets_payload(self.offset))
        if cmd == P.GET_FOCUS:
            return P.encode(P.FOCUS, P.offsets_payload(self.offset))
        if cmd == P.PING:
            return P.encode(P.PONG, b"\x01")
        return P.encode(P.NAK, bytes([P.NAK_UNKNOWN]))

    def _serve(self) -> None:
        dec = P.Decoder()
        for _, data in self._chunks():
            try:
                frames = dec.feed(data)
            except P.ProtocolError:
                frames = []
                out = P.encode(P.NAK, bytes([P.NAK_CRC]))
                os.write(self._master, out)
            for cmd, payload in frames:
                self.received.append((cmd, payload))
                reply = self._reply(cmd, payload)
                if self.mode == "silent":
                    continue
                if self.mode == "slow":
                    time.sleep(self.slow_s)
                if self.mode == "garbage":
                    reply = b"\xff\x13\x37garbage"
                elif self.mode == "bad_crc":
                    reply = reply[:-3] + bytes([reply[-3] ^ 0xFF]) + reply[-2:]
                try:
                    os.write(self._master, reply)
                except OSError:
                    return
