"""The device library's errors: the root of the project's tree and its device and frame branches.

The whole tree, with the daemon's own branches, is drawn in :mod:`niuts_daemon.errors`; this
module holds the part the drivers raise, so that ``drivers`` needs nothing of the daemon::

    NiutsError                      base of everything the project raises on purpose
     +-- DeviceError                a device misbehaved (translated at the driver edge)
     |    +-- DeviceNotConnected    used before connect() or after close(), or the link is gone
     |    +-- DeviceTimeout         no answer within the allowed time
     |    +-- DeviceProtocolError   the device answered something that does not parse or fit
     +-- FrameError                 a frame is missing, late, corrupt or inconsistent

Foreign exceptions (OSError, serial.SerialException, can.CanError, pymodbus's, ...) are
translated into these once, where a driver calls its library, with ``raise ... from exc``, so
the cause stays in the traceback.
"""

from __future__ import annotations


class NiutsError(Exception):
    """Base class of every error this project raises on purpose."""


class DeviceError(NiutsError):
    """A device failed; ``device`` names it (empty for a codec that knows no device)."""

    def __init__(self, device: str, message: str):
        self.device = device
        super().__init__(f"{device}: {message}" if device else message)


class DeviceNotConnected(DeviceError):
    """The device is not connected (never connected, lost, or closed)."""


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""


class DeviceProtocolError(DeviceError):
    """The device answered something that does not parse or does not fit."""


class FrameError(NiutsError):
    """A frame is missing, late, corrupt or inconsistent with its stream.

    ``kind`` is the fault the cycle latches (``frozen_stream``, ``black_frame``, ...).
    """

    def __init__(self, source: str, message: str, seq: int | None = None, kind: str = "frame_error"):
        self.source = source
        self.seq = seq
        self.kind = kind
        where = f"{source}" if seq is None else f"{source} frame {seq}"
        super().__init__(f"{where}: {message}")


__all__ = ["NiutsError", "DeviceError", "DeviceNotConnected", "DeviceTimeout", "DeviceProtocolError", "FrameError"]
