"""The project's exception tree.

::

    NiutsError                      base of everything we raise on purpose
     +-- ConfigError                a configuration file is missing, malformed or invalid
     +-- DeviceError                a device misbehaved (translated at the driver edge)
     |    +-- DeviceNotConnected    used before connect() or after close()
     |    +-- DeviceTimeout         no answer within the allowed time
     |    +-- DeviceProtocolError   the device answered garbage
     +-- FrameError                 a frame is missing, late, corrupt or inconsistent
     +-- KinematicsError            a pose or joint value the robot cannot take
     |    +-- Unreachable           no joint solution, or a joint limit exceeded
     +-- SafetyTrip                 a safety condition turned power off (not an I/O error)

Foreign exceptions (OSError, serial.SerialException, can.CanError, ...) are translated
into these once, at the driver edge, with ``raise ... from exc``.
"""

from __future__ import annotations


class NiutsError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(NiutsError):
    """A configuration file could not be loaded or failed validation.

    ``problems`` lists one human-readable line per problem, each naming the key.
    """

    def __init__(self, path: str, problems: list[str]):
        self.path = path
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{path}: invalid configuration\n{lines}")


class DeviceError(NiutsError):
    """A device failed; ``device`` names it."""

    def __init__(self, device: str, message: str):
        self.device = device
        super().__init__(f"{device}: {message}")


class DeviceNotConnected(DeviceError):
    """The device is not connected (never connected, lost, or closed)."""


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""


class DeviceProtocolError(DeviceError):
    """The device answered something that does not parse or does not fit."""


class FrameError(NiutsError):
    """A frame is missing, late, corrupt or inconsistent with its stream."""

    def __init__(self, source: str, message: str, seq: int | None = None, kind: str = "frame_error"):
        self.source = source
        self.seq = seq
        self.kind = kind  # the fault kind the cycle latches (frozen_stream, black_frame, ...)
        where = f"{source}" if seq is None else f"{source} frame {seq}"
        super().__init__(f"{where}: {message}")


class KinematicsError(NiutsError):
    """A kinematics computation failed."""


class Unreachable(KinematicsError):
    """The requested pose has no joint solution, or a joint would leave its range."""


class SafetyTrip(NiutsError):
    """Power was turned off by a safety condition; ``reason`` is machine-readable."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)
