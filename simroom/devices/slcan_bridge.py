"""A Lawicel (slcan) USB-CAN adapter on a pseudo-terminal, in front of a python-can bus.

Programs open the pty's path with python-can's ``slcan`` interface exactly as they would open
a real CANable / USBtin / Lawicel CANUSB adapter (``/dev/ttyACM0``): ASCII commands ended by
CR, answered with CR (done) or BEL (error). Implemented: ``S0``-``S8`` (bit rate), ``O``
(open), ``L`` (listen only), ``C`` (close), ``V``/``v`` (version), ``N`` (serial number), ``F``
(status flags), ``Z`` (timestamps, accepted and ignored), ``tIIILDD..`` / ``TIIIIIIIILDD..``
(send a standard / extended frame; answered ``z``/``Z``), ``r``/``R`` (remote frames). Frames
on the bus reach the pty as ``t``/``T``/``r``/``R`` lines while the channel is open.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

import can

from simroom.devices.pty import PtyDevice

BITRATES = {
    "S0": 10_000,
    "S1": 20_000,
    "S2": 50_000,
    "S3": 100_000,
    "S4": 125_000,
    "S5": 250_000,
    "S6": 500_000,
    "S7": 800_000,
    "S8": 1_000_000,
}


def encode(msg: can.Message) -> bytes:
    """A CAN frame as an slcan line."""
    if msg.is_extended_id:
        head = ("R" if msg.is_remote_frame else "T") + f"{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = ("r" if msg.is_remote_frame else "t") + f"{msg.arbitration_id:03X}{msg.dlc:d}"
    body = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return (head + body + "\r").encode()


def decode(line: str) -> can.Message:
    """An slcan transmit command as a CAN frame; ValueError on a malformed one."""
    kind = line[0]
    ext = kind in "TR"
    n = 8 if ext else 3
    if len(line) < 1 + n + 1:
        raise ValueError(f"short frame command {line!r}")
    ident = int(line[1 : 1 + n], 16)
    dlc = int(line[1 + n])
    if not 0 <= dlc <= 8 or (not ext and ident > 0x7FF) or ident > 0x1FFFFFFF:
        raise ValueError(f"bad identifier or length in {line!r}")
    remote = kind in "rR"
    data = b"" if remote else bytes.fromhex(line[2 + n : 2 + n + 2 * dlc])
    if not remote and len(data) != dlc:
        raise ValueError(f"frame {line!r} has {len(data)} data bytes, DLC says {dlc}")
    return can.Message(arbitration_id=ident, is_extended_id=ext, is_remote_frame=remote, dlc=dlc, data=data)


class SlcanBridge(PtyDevice):
    """Serve ``bus`` as an slcan adapter on a new pty; :attr:`path` is the device to open."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.is_open = False
        self.listen_only = False
        self.bitrate: int | None = None
        self.errors = 0
        self._wlock = threading.Lock()
        super().__init__()

    def _workers(self) -> list[tuple[str, Callable[[], None]]]:
        return [("slcan-pty", self._serve_pty), ("slcan-bus", self._serve_bus)]

    def _write(self, data: bytes) -> None:
        with self._wlock:
            try:
                os.write(self._master, data)
            except OSError:
                pass

    def _serve_bus(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None and self.is_open and not msg.is_error_frame:
                self._write(encode(msg))

    def _serve_pty(self) -> None:
        buf = b""
        for _, chunk in self._chunks():
            buf += chunk
            while b"\r" in buf:
                line, buf = buf.split(b"\r", 1)
                self._write(self._command(line.decode("ascii", "replace").strip("\n")))

    def _command(self, line: str) -> bytes:
        if not line:
            return b"\r"
        c = line[0]
        try:
            if c in "tTrR":
                if not self.is_open or self.listen_only:
                    raise ValueError("channel not open for sending")
                self.bus.send(decode(line))
                return b"z\r" if c in "tr" else b"Z\r"
            if line in BITRATES:
                if self.is_open:
                    raise ValueError("bit rate change while open")
                self.bitrate = BITRATES[line]
                return b"\r"
            if c == "O" or c == "L":
                self.is_open, self.listen_only = True, c == "L"
                return b"\r"
            if c == "C":
                self.is_open = False
                return b"\r"
            if c == "V":
                return b"V1013\r"
            if c == "v":
                return b"vSTM32\r"
            if c == "N":
                return b"NSIM0\r"
            if c == "F":
                return b"F00\r"
            if c == "Z":
                return b"\r"
            raise ValueError(f"unknown command {line!r}")
        except ValueError:
            self.errors += 1
            return b"\a"
