"""Configuration models of the HIFU driver's focus link (``[focus.driver]``), one per backend."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from drivers.settings import Model


class SimFocusBackend(Model):
    """The simulated HIFU focus driver (electronic steering)."""

    backend: Literal["sim"] = "sim"


class UartFocusBackend(Model):
    """The HIFU driver's focus input on a USB-UART (framed binary protocol with CRC-16)."""

    backend: Literal["uart"] = "uart"
    port: str = Field(min_length=1, description="serial device, e.g. /dev/ttyUSB0")
    baudrate: int = Field(115200)
    range_mm: float = Field(5.0, gt=0, le=20, description="electronic steering range, +- mm")
    reply_timeout_ms: float = Field(50.0, gt=0, le=5000)
    poll_ms: float = Field(
        100.0, gt=0, le=5000, description="a liveness PING at this period; silence or a bad reply faults the link, ms"
    )
