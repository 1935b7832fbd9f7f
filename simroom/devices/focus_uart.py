"""A simulated HIFU driver's focus input on a pseudo-terminal: the protocol of
:mod:`drivers.focus.protocol`, a steering range, and fault knobs (:attr:`mode`: ``"ok"``,
``"silent"``, ``"garbage"``, ``"bad_crc"``, ``"slow"``)."""

from __future__ import annotations

import os
import select
import threading
import time

from drivers.focus import protocol as P
from simroom.devices.pty import close_fds, open_pty


class SimFocusUart:
    def __init__(self, range_mm: float = 5.0):
        self._master, self._slave, self.path = open_pty()
        self.range_mm = range_mm
        self.offset = (0.0, 0.0, 0.0)
        self.mode = "ok"
        self.slow_s = 0.3
        self.received: list[tuple[int, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-focus-uart", daemon=True)

    def start(self) -> SimFocusUart:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        close_fds(self._master, self._slave)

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
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self._master, 1024)
            except OSError:
                return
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
