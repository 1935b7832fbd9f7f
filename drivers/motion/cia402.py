"""The CiA 402 drive profile as data: power states, statusword decoding, controlword commands,
the drive's transition table, and the master's path to Operation Enabled.

Both sides use these tables: the driver (:mod:`drivers.motion.canopen_axis`) to decode what a
drive reports and choose the next command, the simulated drive
(:mod:`simroom.devices.cia402_drive`) to react to commands like a real one. Numbers follow
CiA 402-2 (IEC 61800-7-201) section 6 ("device control").
"""

from __future__ import annotations

import enum
from pathlib import Path

#: the object dictionary of the drives this project speaks to (driver and simulated drive alike)
EDS_PATH = Path(__file__).with_name("niuts_cia402.eds")


class State(enum.Enum):
    """The CiA 402 power states, as the statusword tells them."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: statusword (mask, value) -> state, bits 0-3, 5, 6 (CiA 402 table 30)
STATUSWORD = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

#: state -> the statusword bits 0-6 a drive reports in it (bit 4 "voltage enabled" set when powered)
STATUS_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x31,
    State.SWITCHED_ON: 0x33,
    State.OPERATION_ENABLED: 0x37,
    State.QUICK_STOP_ACTIVE: 0x17,
    State.FAULT_REACTION_ACTIVE: 0x1F,
    State.FAULT: 0x08,
}

# other statusword bits
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWING_ERROR = 1 << 13  # csp: "following error"


class Command(enum.Enum):
    """The controlword commands of the CiA 402 power state machine."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007  # also "disable operation" (from Operation Enabled)
    ENABLE_OPERATION = 0x000F
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    FAULT_RESET = 0x0080


#: controlword (mask, value) -> command, in order of precedence (CiA 402 table 28); fault reset
#: is the rising edge of bit 7 and is checked separately
CONTROLWORD = (
    (0x82, 0x00, Command.DISABLE_VOLTAGE),
    (0x86, 0x02, Command.QUICK_STOP),
    (0x87, 0x06, Command.SHUTDOWN),
    (0x8F, 0x07, Command.SWITCH_ON),
    (0x8F, 0x0F, Command.ENABLE_OPERATION),
)

S, C = State, Command
#: the drive's transitions: (state, command) -> state (CiA 402 figure 20, transitions 2-12, 15, 16)
TRANSITIONS = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): S.SWITCHED_ON,  # 3 (a drive passes through)
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.OPERATION_ENABLED, C.SWITCH_ON): S.SWITCHED_ON,  # 5 disable operation
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
}

#: the master's path to Operation Enabled: state -> the command that moves it one step on
#: (None: wait; FAULT needs an explicit fault reset by the operator, never automatic)
PATH_TO_ENABLED = {
    S.NOT_READY_TO_SWITCH_ON: None,
    S.SWITCH_ON_DISABLED: C.SHUTDOWN,
    S.READY_TO_SWITCH_ON: C.SWITCH_ON,
    S.SWITCHED_ON: C.ENABLE_OPERATION,
    S.OPERATION_ENABLED: None,
    S.QUICK_STOP_ACTIVE: C.DISABLE_VOLTAGE,
    S.FAULT_REACTION_ACTIVE: None,
    S.FAULT: None,
}

#: the path down to Switched On (motor unpowered, brake in): state -> command
PATH_TO_DISABLED = {
    S.OPERATION_ENABLED: C.SWITCH_ON,
    S.QUICK_STOP_ACTIVE: C.DISABLE_VOLTAGE,
}

# modes of operation (0x6060)
MODE_PROFILE_POSITION = 1
MODE_CSP = 8

# EMCY error codes used here (CiA 301 / CiA 402)
EMCY_HEARTBEAT = 0x8130  # life guard or heartbeat error
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_POSITION_LIMIT = 0x8612  # software position limit
EMCY_OVERCURRENT = 0x2310
EMCY_GENERIC = 0x1000


def decode_status(word: int) -> State:
    """The power state a statusword reports."""
    for mask, value, state in STATUSWORD:
        if word & mask == value:
            return state
    raise ValueError(f"statusword 0x{word:04X} matches no CiA 402 state")


def decode_control(word: int, previous: int = 0) -> Command | None:
    """The command a controlword gives, given the previous one (fault reset is an edge)."""
    if word & 0x80 and not previous & 0x80:
        return Command.FAULT_RESET
    if word & 0x80:
        return None  # bit 7 held: no state change
    for mask, value, cmd in CONTROLWORD:
        if word & mask == value:
            return cmd
    return None
