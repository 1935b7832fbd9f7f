"""The project's exception tree, all of it, in one place.

::

    NiutsError                      base of everything we raise on purpose
     +-- ConfigError                a configuration file is missing, malformed or invalid
     +-- DeviceError                a device misbehaved (translated at the driver edge)
     |    +-- DeviceNotConnected    used before connect() or after close(), or the link is gone
     |    +-- DeviceTimeout         no answer within the allowed time
     |    +-- DeviceProtocolError   the device answered garbage
     |    |    +-- ProtocolError    bytes that are not a focus-link frame (drivers.focus.protocol)
     |    |    +-- WireError        bytes that break the room link's framing (drivers.roomlink.wire)
     |    +-- SclError              the SCL drive refused a command or answered wrongly (drivers.motion.scl)
     |    +-- ReadBackMismatch      the trip line read back something other than the safe state
     +-- FrameError                 a frame is missing, late, corrupt or inconsistent
     +-- KinematicsError            a pose or joint value the robot cannot take
     |    +-- Unreachable           no joint solution, or a joint limit exceeded
     +-- TemplateError              a template cannot be built or loaded (niuts_daemon.tracking.template)
     +-- SafetyTrip                 a safety condition turned power off (not an I/O error)
     +-- OperatorError              an operator's command that was not carried out
          +-- RequestError          a malformed, unknown or unauthorised request (operator.requests)
          +-- Refused               a valid command that cannot be carried out now (operations)
          +-- CtlError              ``niuts ctl`` could not get its command done (operator.client)

The device and frame branches live in :mod:`drivers.errors` (the drivers are a library of
their own) and are re-exported here. Foreign exceptions (OSError, serial.SerialException,
can.CanError, ...) are translated into these once, at the driver edge, with
``raise ... from exc``.
"""

from __future__ import annotations

from drivers.errors import (
    DeviceError,
    DeviceNotConnected,
    DeviceProtocolError,
    DeviceTimeout,
    FrameError,
    NiutsError,
)


class ConfigError(NiutsError):
    """A configuration file could not be loaded or failed validation.

    ``problems`` lists one human-readable line per problem, each naming the key.
    """

    def __init__(self, path: str, problems: list[str]):
        self.path = path
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{path}: invalid configuration\n{lines}")


class KinematicsError(NiutsError):
    """A kinematics computation failed."""


class Unreachable(KinematicsError):
    """The requested pose has no joint solution, or a joint would leave its range."""


class SafetyTrip(NiutsError):
    """Power was turned off by a safety condition; ``reason`` is machine-readable."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class OperatorError(NiutsError):
    """An operator's command was not carried out (bad request, refused now, or not delivered)."""


__all__ = [
    "NiutsError",
    "ConfigError",
    "DeviceError",
    "DeviceNotConnected",
    "DeviceTimeout",
    "DeviceProtocolError",
    "FrameError",
    "KinematicsError",
    "Unreachable",
    "SafetyTrip",
    "OperatorError",
]
