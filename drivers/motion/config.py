"""Configuration models of the motor axes' drives (``[motion.axes.drive]``), one per backend."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from drivers.settings import Model


class SimAxisBackend(Model):
    """An axis of the simulated room: follows its setpoint at once, within its speed limit."""

    backend: Literal["sim"] = "sim"


class CanBusConfig(Model):
    """A CAN bus through python-can: any interface it has (socketcan, pcan, kvaser, slcan, virtual, ...)."""

    interface: str = Field(
        min_length=1, description="python-can interface name, e.g. socketcan, pcan, kvaser, slcan, virtual"
    )
    channel: str = Field(
        min_length=1, description="interface channel: can0, PCAN_USBBUS1, /dev/ttyACM0 (slcan), or a virtual bus name"
    )
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000, description="bit/s")
    master_node_id: int = Field(127, ge=1, le=127, description="node id of this master's heartbeat (0x700 + id)")
    master_heartbeat_ms: float = Field(
        10.0, ge=1.0, le=100.0, description="the master's heartbeat period while the cycle waits for frames, ms"
    )
    master_heartbeat_consumer_ms: int = Field(
        30, ge=10, le=65535, description="drives fault when the master's heartbeat is missing this long, ms"
    )
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="further python-can Bus arguments, e.g. {sleep_after_open = 0} for slcan"
    )

    @model_validator(mode="after")
    def _consumer_outlasts_a_late_heartbeat(self) -> CanBusConfig:
        # the master's heartbeat comes from the cycle (a cycle's work lies between two of them):
        # a consumer time under two periods would stop the drives on one late heartbeat
        if self.master_heartbeat_consumer_ms < 2 * self.master_heartbeat_ms:
            raise ValueError(
                f"master_heartbeat_consumer_ms = {self.master_heartbeat_consumer_ms} is less than two "
                f"master_heartbeat_ms periods ({self.master_heartbeat_ms:g} ms): one late heartbeat would stop the drives"
            )
        return self


class Cia402AxisBackend(Model):
    """A CiA 402 servo drive over CANopen (cyclic synchronous position by PDO)."""

    backend: Literal["cia402"] = "cia402"
    bus: CanBusConfig
    node_id: int = Field(ge=1, le=127)
    counts_per_unit: float = Field(
        gt=0, description="encoder counts per mm (linear) or per degree (rotary); Table 2: 1500.83/mm, 100/deg"
    )
    heartbeat_ms: int = Field(10, ge=5, le=1000, description="the drive's own heartbeat period (0x1017), ms")
    max_heartbeat_age_ms: float = Field(
        25.0, gt=0, description="a drive heartbeat older than this is a fault (the master's consumer time), ms"
    )
    tpdo_period_ms: int = Field(10, ge=1, le=1000, description="TPDO1 (statusword, actual position) event timer, ms")
    following_error_window: float = Field(2.0, gt=0, description="following error window (0x6065), mm or deg")
    following_error_time_ms: int = Field(50, ge=0, le=65535, description="following error time out (0x6066), ms")
    max_speed: float | None = Field(
        None, gt=0, description="drive's max profile velocity (0x607F), units/s; default the joint's max_speed"
    )
    max_accel: float | None = Field(
        None,
        gt=0,
        description="drive's acceleration limit (0x6083), units/s^2; default twice the joint's max_accel (the "
        "servo's own; 500 without one): the drive follows the servo's fastest change with room to spare",
    )
    comm_loss_option: int = Field(
        1, ge=1, le=3, description="0x6007 on a lost heartbeat: 1 fault, 2 disable voltage, 3 quick stop"
    )
    quick_stop_option: int = Field(
        2, ge=1, le=3, description="0x605A: stop on the quick stop ramp, then switch on disabled"
    )
    fault_reaction_option: int = Field(
        2, ge=0, le=2, description="0x605E: 0 coast, 1 slow-down ramp, 2 quick stop ramp"
    )
    sdo_timeout_s: float = Field(0.5, gt=0, le=10)
    enable_timeout_s: float = Field(1.0, gt=0, le=30, description="time allowed to reach Operation Enabled, s")

    @model_validator(mode="after")
    def _age_limit_outlasts_a_late_heartbeat(self) -> Cia402AxisBackend:
        # CiA 301 practice: a consumer time of 2-3 producer periods, so that one heartbeat lost
        # or late on a loaded bus is not a fault and two in a row are
        if self.max_heartbeat_age_ms < 2 * self.heartbeat_ms:
            raise ValueError(
                f"max_heartbeat_age_ms = {self.max_heartbeat_age_ms:g} is less than two heartbeat_ms periods "
                f"({self.heartbeat_ms} ms): one late heartbeat would fault the drive"
            )
        return self


class SclAxisBackend(Model):
    """A servo drive speaking Applied Motion's SCL over RS-232 (the beam-rotation axis J1)."""

    backend: Literal["scl"] = "scl"
    port: str = Field(min_length=1, description="serial device, e.g. /dev/ttyS0 or /dev/serial/by-id/...")
    baudrate: int = Field(9600, description="SCL drives: 9600 by default, up to 115200")
    steps_per_rev: int = Field(
        36000, ge=200, le=409600, description="electronic gearing (EG); Table 2: 36000 pulses/rev for J1"
    )
    steps_per_unit: float = Field(100.0, gt=0, description="steps per degree (rotary) or mm (linear)")
    max_accel: float = Field(3600.0, gt=0, description="acceleration and deceleration, units/s^2")
    reply_timeout_ms: float | None = Field(
        None,
        gt=0,
        le=5000,
        description="every reply must come within this, ms; default: from the baud rate and each command's "
        "longest reply (drivers.motion.scl.reply_timeout_s)",
    )
    poll_ms: float = Field(
        2.0, gt=0, le=1000, description="idle time of the line between two position/status polls, ms"
    )
