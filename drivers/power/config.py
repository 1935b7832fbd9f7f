"""Configuration models of the HIFU output unit (``[hifu.output]``), one per backend."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from drivers.settings import Model


class SimPowerBackend(Model):
    """The simulated HIFU output unit in the simulated room."""

    backend: Literal["sim"] = "sim"


class ModbusPowerBackend(Model):
    """An analog-output module over Modbus TCP or RTU (the amplifier's drive level) with a
    digital output (its enable) and a host watchdog (communication timeout -> safe outputs)."""

    backend: Literal["modbus"] = "modbus"
    transport: Literal["tcp", "rtu"] = Field(
        "tcp", description="Modbus TCP (host, port) or RTU on a serial line (serial_port, baudrate)"
    )
    host: str = Field("127.0.0.1", min_length=1, description="TCP: the module's address, e.g. 192.168.1.20")
    port: int = Field(502, ge=1, le=65535, description="TCP port")
    serial_port: str | None = Field(None, min_length=1, description="RTU: the serial device, e.g. /dev/ttyUSB1")
    baudrate: int = Field(115200, ge=1200, le=921600, description="RTU line speed, bit/s (8N1)")
    device_id: int = Field(1, ge=0, le=247, description="Modbus unit id")
    level_register: int = Field(0, ge=0, le=65535, description="holding register of the analog output")
    level_full_scale: int = Field(
        32767, ge=1, le=65535, description="raw value at the calibrated full scale (level 1.0)"
    )
    enable_coil: int = Field(0, ge=0, le=65535, description="coil of the amplifier enable")
    watchdog_register: int = Field(100, ge=0, le=65535, description="holding register of the host watchdog timeout")
    watchdog_unit_ms: float = Field(
        1.0, gt=0, description="unit of that register, ms (e.g. 100 for modules that count in 0.1 s)"
    )
    watchdog_timeout_ms: float = Field(
        100.0, gt=0, le=10000, description="outputs go safe when the module hears nothing for this long, ms"
    )
    watchdog_tripped_input: int = Field(
        0, ge=0, le=65535, description="discrete input set while the watchdog holds the outputs safe"
    )
    timeout_s: float = Field(0.05, gt=0, le=5, description="one request's timeout, s")
    watchdog_check_s: float = Field(
        1.0, gt=0, le=60, description="how often the host watchdog's register and tripped input are read again, s"
    )

    @property
    def watchdog_raw(self) -> int:
        """The register's value: the timeout in units, rounded down (never longer than configured)."""
        return math.floor(self.watchdog_timeout_ms / self.watchdog_unit_ms + 1e-9)

    @model_validator(mode="after")
    def _host_watchdog_cannot_be_configured_away(self) -> ModbusPowerBackend:
        # 0 units is "watchdog off" to the module; more than the register holds would wrap
        raw = self.watchdog_raw
        if raw < 1:
            raise ValueError(
                f"watchdog_timeout_ms = {self.watchdog_timeout_ms:g} is less than one unit of "
                f"watchdog_unit_ms = {self.watchdog_unit_ms:g}: it rounds down to 0, which the module reads as "
                "'host watchdog off'"
            )
        if raw > 65535:
            raise ValueError(
                f"watchdog_timeout_ms = {self.watchdog_timeout_ms:g} is {raw} units of {self.watchdog_unit_ms:g} ms: "
                "more than the register holds (65535)"
            )
        return self

    @model_validator(mode="after")
    def _rtu_needs_a_port(self) -> ModbusPowerBackend:
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("transport = rtu needs serial_port")
        return self
