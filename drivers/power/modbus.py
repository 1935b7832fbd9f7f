"""The HIFU output unit over Modbus TCP or RTU (pymodbus, async client): an analog output sets the
amplifier drive level, a coil is the amplifier enable.

* Every write is read back (the register and the coil) and compared; a mismatch, a Modbus
  exception or a timeout faults the output, with the reason. Turning on writes the level
  first, then the enable; turning off the enable first, then the level.
* The module's own **host watchdog** is configured at connect (the timeout written and read
  back) and must be confirmed before the output may be activated (armed): it is the off path
  that does not depend on this process being alive. While active, the daemon writes every
  cycle, which keeps the watchdog fed; a dead or hung daemon stops feeding it and the module
  drives its outputs safe by itself. The timeout is written rounded down (never longer than
  configured; a timeout under one unit is refused by the configuration, as 0 is "off"), and
  every ``watchdog_check_s`` the register and the watchdog-tripped input are read again: a
  module that lost its setting (it rebooted) or went safe by itself faults the output.
* :meth:`safe_off` (level 0, enable off) never raises, is shielded from cancellation and
  bounded by the request timeout.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

import structlog
from pymodbus import FramerType
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.base import DeviceState, PowerSpec
from drivers.errors import DeviceError, DeviceNotConnected, DeviceProtocolError, DeviceTimeout
from drivers.lifecycle import LifecycleMixin
from drivers.power.config import ModbusPowerBackend

log = structlog.get_logger("power")


class ModbusPowerOutput(LifecycleMixin):
    """The HIFU output unit on Modbus: the amplifier's drive level and enable, each write read back.

    ``spec`` and ``ctx`` are what every backend is built with; this one needs neither (its
    request timeout is its own), so ``niuts safe-off`` builds it from the model alone.
    """

    def __init__(
        self, cfg: ModbusPowerBackend, spec: PowerSpec | None = None, ctx: object = None, *, name: str = "power:modbus"
    ):
        self.cfg = cfg
        where = self.cfg.serial_port if self.cfg.transport == "rtu" else f"{self.cfg.host}:{self.cfg.port}"
        self.name = f"{name}({where})"
        self.client: AsyncModbusTcpClient | AsyncModbusSerialClient | None = None
        self._output = (0.0, False)
        self._read_back: tuple[float, bool, float] | None = None  # (level, enable, CLOCK_MONOTONIC)
        self.watchdog_confirmed = False
        self._connects = 0
        self._lock = asyncio.Lock()
        self._t_watchdog_check = 0.0
        # when another connection of ours (the cycle watchdog's trip line) last sent the enable
        # off, CLOCK_MONOTONIC: an enable that reads back off after such an off is that off
        self.off_elsewhere_t: Callable[[], float | None] | None = None
        # ... and its last level 0: a level read back 0 after such a write is that off
        self.level0_elsewhere_t: Callable[[], float | None] | None = None

    @property
    def output(self) -> tuple[float, bool]:
        """The last level and enable the module read back."""
        return self._output

    @property
    def link_up(self) -> bool:
        """A client is held (a failed safe off drops it; :meth:`reset_fault` makes a new one)."""
        return self.client is not None

    @property
    def connects(self) -> int:
        """Verified connects so far (the cycle watchdog re-makes its own line only after a new one)."""
        return self._connects

    @property
    def read_back(self) -> tuple[float, bool, float] | None:
        """What the module last reported (level, enable, CLOCK_MONOTONIC time of the read),
        or None while the link is down: no connection, or its last request failed."""
        return self._read_back if self.client is not None else None

    async def _call(self, what: str, request):
        """``request()`` makes the pymodbus call; it is made inside the guard, since pymodbus
        raises ``ConnectionException`` at the call itself (not at the await) once the link is gone."""
        try:
            async with asyncio.timeout(self.cfg.timeout_s * 2):
                r = await request()
        except TimeoutError as exc:
            self._read_back = None  # no answer: what the module puts out is unknown now
            raise DeviceTimeout(self.name, f"{what}: {type(exc).__name__} {exc}".strip()) from exc
        except (ModbusException, OSError) as exc:
            self._read_back = None
            raise DeviceError(self.name, f"{what}: {type(exc).__name__} {exc}".strip()) from exc
        if r.isError():
            raise DeviceError(self.name, f"{what}: Modbus exception {getattr(r, 'exception_code', '?')}")
        return r

    async def _read_one(self, what: str, request, kind: str):
        """The one value a read of count 1 returns (its ``registers`` or ``bits``): a reply that
        carries none (byte count 0) is a named DeviceProtocolError, not an IndexError that ends
        the caller (the cycle's write, the start-up) unnamed."""
        values = getattr(await self._call(what, request), kind)
        if not values:
            self._read_back = None  # the module's outputs are unknown now
            raise DeviceProtocolError(self.name, f"{what}: the reply carries no value")
        return values[0]

    async def connect(self) -> None:
        """Connect, write the safe state and set the host watchdog (read back)."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        c = self.cfg
        if c.transport == "rtu":
            if c.serial_port is None:  # the config's validator refuses rtu without serial_port
                raise DeviceError(self.name, "transport = rtu needs serial_port")
            self.client = AsyncModbusSerialClient(
                c.serial_port,
                framer=FramerType.RTU,
                baudrate=c.baudrate,
                timeout=c.timeout_s,
                retries=0,
                reconnect_delay=0,
            )
        else:
            self.client = AsyncModbusTcpClient(
                c.host, port=c.port, timeout=c.timeout_s, retries=0, reconnect_delay=0
            )  # we reconnect ourselves
        try:
            if not await self.client.connect():
                raise DeviceError(self.name, f"cannot connect to the output module at {self.name}")
            await self._write(0.0, False)
            raw = c.watchdog_raw
            try:
                await self._call(
                    "write host watchdog",
                    lambda: self.client.write_register(c.watchdog_register, raw, device_id=c.device_id),
                )
                back = await self._read_one(
                    "read host watchdog",
                    lambda: self.client.read_holding_registers(c.watchdog_register, count=1, device_id=c.device_id),
                    "registers",
                )
                self.watchdog_confirmed = back == raw
                if not self.watchdog_confirmed:
                    log.error("host_watchdog_unconfirmed", device=self.name, wrote=raw, read=back)
            except DeviceError as exc:
                log.error("host_watchdog_unconfirmed", device=self.name, error=str(exc))
                self.watchdog_confirmed = False
        except BaseException:
            self.client.close()
            self.client = None
            raise
        self._connects += 1  # the cycle watchdog re-makes its own line only after a verified connect
        self._set_state(
            DeviceState.INACTIVE, host_watchdog_ms=c.watchdog_timeout_ms if self.watchdog_confirmed else None
        )

    async def activate(self) -> None:
        """Allowed to put out power only once the module's host watchdog is confirmed."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        if not self.watchdog_confirmed:
            raise DeviceError(self.name, "the module's host watchdog could not be confirmed: refusing to arm")
        self._set_state(DeviceState.ACTIVE)

    async def _write(self, level: float, enable: bool) -> None:
        c = self.cfg
        raw = int(round(level * c.level_full_scale))
        t_begin = time.monotonic()
        async with self._lock:
            cl = self.client
            if cl is None:
                raise DeviceError(self.name, "not connected")
            steps = [
                ("write enable", lambda: cl.write_coil(c.enable_coil, enable, device_id=c.device_id)),
                ("write level", lambda: cl.write_register(c.level_register, raw, device_id=c.device_id)),
            ]
            for what, request in steps if not enable else steps[::-1]:
                await self._call(what, request)
            lvl = await self._read_one(
                "read back level",
                lambda: cl.read_holding_registers(c.level_register, count=1, device_id=c.device_id),
                "registers",
            )
            en = bool(
                await self._read_one(
                    "read back enable", lambda: cl.read_coils(c.enable_coil, count=1, device_id=c.device_id), "bits"
                )
            )
        t_end = time.monotonic()
        self._read_back = (lvl / c.level_full_scale, en, t_end)
        if (
            enable
            and (not en or lvl == 0)
            and lvl in (raw, 0)
            and (en or self._sent_within(self.off_elsewhere_t, t_begin, t_end))
            and (lvl == raw or self._sent_within(self.level0_elsewhere_t, t_begin, t_end))
        ):
            # our own trip line (the early screen, a device's fault) sent its off, the enable off
            # then the level 0, between this write's start and its read-back: the module did what
            # it was told, last, and holds no power. Each part found off must be one our line
            # sent within that window: an enable read back off, its enable off; a level read back
            # 0, its level 0. Its two writes may straddle ours: the enable off before our enable,
            # the level 0 after our level, leaves level 0 with the enable on (seen at 30 frames/s
            # in the room; the trip line's confirmation writes the enable off again). Any
            # read-back with power in it, or with a part off that no off of ours explains, is a fault.
            log.info("power_off_by_trip_line", device=self.name, level=level, read_back=(lvl, en))
            self._output = (level if lvl == raw else 0.0, en)
            return
        if lvl != raw or en != enable:
            self._fault(f"read-back level {lvl} enable {en} != written level {raw} enable {enable}")
            raise DeviceError(
                self.name, f"read-back level {lvl}, enable {en} does not match the written level {raw}, enable {enable}"
            )
        self._output = (level, enable)

    @staticmethod
    def _sent_within(when: Callable[[], float | None] | None, t0: float, t1: float) -> bool:
        t = when() if when is not None else None
        return t is not None and t0 <= t <= t1

    async def set_output(self, level: float, enable: bool) -> None:
        """Write level and enable, read both back; a failure faults the output."""
        if not (isinstance(level, (int, float)) and math.isfinite(level) and 0.0 <= level <= 1.0):
            raise DeviceError(self.name, f"level {level!r} outside the calibrated range [0, 1]")
        if level > 0 or enable:
            self._require(DeviceState.ACTIVE)
        if self.client is None:
            raise DeviceError(
                self.name, "not connected (dropped after a failed safe off: the host watchdog holds the output safe)"
            )
        try:
            await self._check_host_watchdog()
            await self._write(level, enable)
        except DeviceError as exc:
            self._fault(str(exc))
            raise

    async def _check_host_watchdog(self) -> None:
        """Every ``watchdog_check_s``, before a write: the timeout register still holds what was
        written, and the module has not gone safe by itself since the last write (DeviceError)."""
        c = self.cfg
        now = asyncio.get_running_loop().time()
        if now < self._t_watchdog_check:
            return
        self._t_watchdog_check = now + c.watchdog_check_s
        cl = self.client
        if cl is None:  # only called while connected
            raise DeviceNotConnected(self.name, "no Modbus client to check the host watchdog with")
        try:
            back = await self._read_one(
                "read host watchdog",
                lambda: cl.read_holding_registers(c.watchdog_register, count=1, device_id=c.device_id),
                "registers",
            )
            tripped = await self._read_one(
                "read watchdog tripped",
                lambda: cl.read_discrete_inputs(c.watchdog_tripped_input, count=1, device_id=c.device_id),
                "bits",
            )
        except DeviceError:
            self._t_watchdog_check = 0.0  # a link that fails is the write's to name (it follows); check again next time
            return
        if back != c.watchdog_raw:
            self.watchdog_confirmed = False
            raise DeviceError(
                self.name,
                f"the module's host watchdog reads {back}, not {c.watchdog_raw}: it lost its setting (rebooted?)",
            )
        if tripped and self._output[1]:
            raise DeviceError(self.name, "the module's host watchdog tripped: it drove its outputs safe by itself")

    async def safe_off(self) -> None:
        """Level 0, enable off, read back. Never raises. When that fails, the connection is
        dropped: a module that takes requests but not writes would otherwise be kept alive by
        them, and its host watchdog, the next layer, acts only on silence."""
        if self.client is None:
            return
        try:
            await asyncio.shield(self._write(0.0, False))
        except Exception as exc:
            log.error(
                "safe_off_failed", device=self.name, error=str(exc), then="silent: the host watchdog turns it off"
            )
            self._fault(f"safe off failed: {exc}")
            client, self.client = self.client, None
            if client is not None:  # two safe offs that failed together: the first one dropped it
                client.close()

    async def reset_fault(self) -> None:
        """After an acknowledged fault: a fresh connection, the safe state written and the host
        watchdog confirmed again (INACTIVE: arming activates it)."""
        if self.client is not None:
            self.client.close()
            self.client = None
        self._set_state(DeviceState.UNCONFIGURED, why="reset after a fault")
        await self.connect()

    async def deactivate(self) -> None:
        """Safe off, then INACTIVE."""
        await self.safe_off()
        if self._state is DeviceState.ACTIVE:
            self._set_state(DeviceState.INACTIVE)

    async def close(self) -> None:
        """Safe off, then drop the client: CLOSED."""
        await self.safe_off()
        if self.client is not None:
            self.client.close()
            self.client = None
        self._set_state(DeviceState.CLOSED)
