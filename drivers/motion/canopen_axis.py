"""A CiA 402 servo drive over CANopen (the ``canopen`` library on python-can): one robot joint.

Start-up (:meth:`Cia402Axis.connect`), all SDO work in the bus's thread, never on the loop:
NMT reset communication and the boot-up message; the device type (0x1000, profile 402)
checked; the configuration written and **read back and compared** (a drive that does not keep
a value is refused, naming the object): mode of operation (8, cyclic synchronous position),
interpolation period (0x60C2, the frame period), software position limits (0x607D, the
joint's range), velocity and acceleration limits (0x607F, 0x6083), following error window and
time (0x6065, 0x6066), the drive's heartbeat (0x1017), its consumer of the master's heartbeat
(0x1016) and its reaction to losing it (0x6007), quick stop and fault reactions (0x605A,
0x605E); RPDO1 (controlword, target position) and TPDO1 (statusword, actual position, event
timer) mapped; NMT start; the first TPDO awaited.

Running: :meth:`activate` walks the CiA 402 power state machine to Operation Enabled by the
table :data:`drivers.motion.cia402.PATH_TO_ENABLED`, one command per statusword change, each
awaited with a timeout (a fault is never reset automatically); :meth:`command` sends the
setpoint by RPDO (the drive takes it at the cycle's SYNC); :meth:`actual` is the last TPDO's
position and its arrival time. The driver itself watches each drive's heartbeat age and NMT
state, TPDO age, statusword (state, following error) and EMCY; any of them faults the axis,
with the reason. An EMCY that is not 8 bytes is an :class:`EmcyFormatError`, which faults the
axis too (the canopen library would log it and drop it).
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import TYPE_CHECKING

import canopen
import structlog
from canopen.emcy import EmcyConsumer

from drivers.base import AxisSpec, DeviceState
from drivers.errors import DeviceError, DeviceProtocolError, DeviceTimeout
from drivers.lifecycle import stop_task
from drivers.motion import cia402
from drivers.motion.axis import AxisBase
from drivers.motion.cia402 import Command, State
from drivers.motion.config import Cia402AxisBackend
from drivers.registry import DeviceContext

if TYPE_CHECKING:
    from drivers.motion.canopen_bus import CanBus

log = structlog.get_logger("cia402")

EDS = cia402.EDS_PATH
PROFILE_402 = 402
#: CiA 301: an EMCY carries the error code (2 bytes), the error register (1) and 5 bytes of the maker's
EMCY_BYTES = 8
#: the drive's acceleration limit over the servo's own, by default (``max_accel`` unset). The
#: servo changes each setpoint's velocity by up to max_accel x period; cyclic synchronous
#: position makes that a step, which a drive held to the same limit follows only by lagging:
#: a catch-up at the servo's limits lagged 1.6 mm at 30 frames/s and 2.0 mm at 15 (the
#: following error window is 2 mm), 0.5 and 1.0 mm with twice the limit (simulated, 2 ms ticks)
DRIVE_ACCEL_HEADROOM = 2.0


class EmcyFormatError(DeviceProtocolError):
    """An EMCY frame that is not the 8 bytes CiA 301 defines: the drive reports an emergency
    that cannot be read, which is a fault of the drive, not a message to drop."""


class Cia402Axis(AxisBase):
    """One CiA 402 drive (node ``node_id`` on its bus) driving one joint."""

    def __init__(self, cfg: Cia402AxisBackend, spec: AxisSpec, ctx: DeviceContext):
        self.cfg = cfg
        self.spec = spec
        self.joint = spec.joint
        self.name = f"axis:{spec.joint}(cia402 node {cfg.node_id})"
        self._ctx = ctx
        self.k = cfg.counts_per_unit
        self.max_tpdo_age = spec.max_status_age_s
        self.period_s = spec.period_s
        self._t_hb_heard: float | None = None  # written by the CAN notifier's thread only
        self.bus: CanBus | None = None
        self.node: canopen.RemoteNode | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.statusword: int | None = None
        self.position: float | None = None
        self.t_tpdo: float | None = None
        self.t_heartbeat: float | None = None
        self.nmt_reported: int | None = None
        self.emcy: list[tuple[int, str]] = []
        self._status_changed: asyncio.Event | None = None
        self._bootup: asyncio.Event | None = None
        self._subs: list[tuple[int, object]] = []
        self._monitor: asyncio.Task | None = None

    def _last_tpdo(self) -> tuple[int, float, float]:
        """The last TPDO's statusword, position (joint units) and arrival time (monotonic s).
        :meth:`connect` awaits the first TPDO, so only a call before it finds none (DeviceError)."""
        if self.statusword is None or self.position is None or self.t_tpdo is None:
            raise DeviceError(self.name, "no TPDO from the drive yet")
        return self.statusword, self.position, self.t_tpdo

    # -- notifier-thread callbacks: record, and hand anything that matters to the loop -----
    def _on_tpdo(self, m) -> None:
        sw = int(m["Statusword"].raw)
        pos = int(m["Position actual value"].raw) / self.k
        now = time.monotonic()
        off = self._fast_off
        if off is not None and self._state is DeviceState.ACTIVE and sw != self.statusword:
            why = self._status_problem(sw)
            if why:
                off(f"{self.name}: {why}")
        self._loop.call_soon_threadsafe(self._tpdo_in_loop, sw, pos, now)

    def _tpdo_in_loop(self, sw: int, pos: float, now: float) -> None:
        changed = sw != self.statusword
        self.statusword, self.position, self.t_tpdo = sw, pos, now
        if changed and self._status_changed is not None:
            self._status_changed.set()
        if self._state is DeviceState.ACTIVE:
            why = self._status_problem(sw)
            if why:
                self._fault(why)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic()
        self._t_hb_heard = now  # in this (the notifier's) thread: for heartbeat_overdue()
        state = data[0] & 0x7F if data else None
        self._loop.call_soon_threadsafe(self._heartbeat_in_loop, state, now)

    def _heartbeat_in_loop(self, state: int | None, now: float) -> None:
        self.t_heartbeat, self.nmt_reported = now, state
        if state == 0 and self._bootup is not None:
            self._bootup.set()
        elif state == 0 and self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            self._fault("drive rebooted (boot-up message)")

    def heartbeat_overdue(self, now: float) -> str | None:
        """Thread-safe, for the cycle watchdog's thread: the reason when this enabled drive's
        heartbeat, as the CAN listener heard it, is older than its limit."""
        t = self._t_hb_heard
        if self._state is not DeviceState.ACTIVE or t is None:
            return None
        age = now - t
        return (
            f"{self.name}: drive heartbeat {age * 1e3:.0f} ms old"
            if age > self.cfg.max_heartbeat_age_ms / 1000.0
            else None
        )

    def _on_emcy_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Every frame on this drive's EMCY COB-ID, before the canopen library parses it: the
        library's parser raises on a short frame, and its listener logs that and drops the frame,
        so a drive's emergency would be lost. A malformed one faults the axis (power off first,
        from this thread); a well-formed one goes to the library's consumer and to :meth:`_on_emcy`."""
        if len(data) != EMCY_BYTES:
            err = EmcyFormatError(
                self.name, f"EMCY of {len(data)} bytes ({bytes(data).hex() or 'empty'}): CiA 301 EMCY has {EMCY_BYTES}"
            )
            off = self._fast_off
            if off is not None and self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
                off(str(err))
            if self._loop is not None:
                self._loop.call_soon_threadsafe(self._malformed_in_loop, err)
            return
        node = self.node
        if node is not None:  # None once closed: a frame still in the listener's hands
            EmcyConsumer.on_emcy(node.emcy, can_id, data, timestamp)

    def _malformed_in_loop(self, err: DeviceProtocolError) -> None:
        log.error("malformed_frame", device=self.name, error=str(err))
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            self._fault(str(err).removeprefix(f"{self.name}: "))

    def _on_emcy(self, err) -> None:
        off = self._fast_off
        if off is not None and int(err.code) != 0 and self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            off(f"{self.name}: EMCY 0x{int(err.code):04X}")
        self._loop.call_soon_threadsafe(self._emcy_in_loop, int(err.code), err.get_desc() or "", int(err.register))

    def _emcy_in_loop(self, code: int, desc: str, register: int) -> None:
        if code == 0:  # error reset / no error
            return
        self.emcy.append((code, desc))
        log.error("emcy", device=self.name, code=f"0x{code:04X}", desc=desc, register=register)
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            self._fault(f"EMCY 0x{code:04X} {desc}".strip())

    def _status_problem(self, sw: int) -> str:
        try:
            state = cia402.decode_status(sw)
        except ValueError as exc:
            return str(exc)
        if state is not State.OPERATION_ENABLED:
            return f"drive left operation enabled: {state.value} (statusword 0x{sw:04X})"
        if sw & cia402.SW_FOLLOWING_ERROR:
            return "following error"
        return ""

    # -- start-up -------------------------------------------------------------------------
    async def connect(self) -> None:
        """Boot, check, configure (read back) and start the drive; ends INACTIVE, disabled."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        self._loop = asyncio.get_running_loop()
        self._status_changed = asyncio.Event()
        self._bootup = asyncio.Event()
        self.bus = await self._ctx.can_bus(self.cfg.bus)
        net = self.bus.network
        try:
            node = canopen.RemoteNode(self.cfg.node_id, canopen.import_od(str(EDS), self.cfg.node_id))
            node.sdo.RESPONSE_TIMEOUT = self.cfg.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1
            self.node = node
            # add_node subscribes node.emcy.on_emcy to the EMCY COB-ID (and remove_network
            # unsubscribes it by name): the frame's check goes in its place
            node.emcy.on_emcy = self._on_emcy_frame  # type: ignore[method-assign]
            net.add_node(node)
            hb = 0x700 + self.cfg.node_id
            net.subscribe(hb, self._on_heartbeat)
            self._subs.append((hb, self._on_heartbeat))
            node.emcy.add_callback(self._on_emcy)
            # NMT: reset communication, wait for the boot-up message
            node.nmt.send_command(0x82)
            try:
                async with asyncio.timeout(max(1.0, 4 * self.cfg.sdo_timeout_s)):
                    await self._bootup.wait()
            except TimeoutError as exc:
                raise DeviceTimeout(
                    self.name, "no boot-up message after NMT reset communication: is the drive powered and on this bus?"
                ) from exc
            self._bootup = None
            await self.bus.run(self._configure_blocking)
            node.nmt.send_command(0x01)  # start: OPERATIONAL
            try:
                async with asyncio.timeout(max(0.5, 10 * self.cfg.tpdo_period_ms / 1000.0)):
                    while self.t_tpdo is None:
                        self._status_changed.clear()
                        await self._status_changed.wait()
            except TimeoutError as exc:
                raise DeviceTimeout(self.name, "no TPDO after NMT start") from exc
            t_end = time.monotonic() + 3 * self.cfg.heartbeat_ms / 1000.0 + 0.2
            while self.nmt_reported != 0x05:  # its heartbeat must say it is operational
                if time.monotonic() > t_end:
                    raise DeviceError(
                        self.name,
                        f"drive's heartbeat reports NMT state {self.nmt_reported}, not operational, after NMT start",
                    )
                await asyncio.sleep(0.002)
        except BaseException:
            await self._teardown()
            raise
        sw, pos, _t = self._last_tpdo()
        self._set_state(DeviceState.INACTIVE, position=round(pos, 4), status=f"0x{sw:04X}")
        self._monitor = asyncio.create_task(self._watch(), name=f"watch {self.name}")

    async def _watch(self) -> None:
        """Check the drive's heartbeat age, NMT state and TPDO age every 5 ms, so a silent drive
        faults the axis (and power goes off) as soon as a limit passes, between cycles too."""
        while True:
            await asyncio.sleep(0.005)
            if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
                ok, why = self.healthy
                if not ok:
                    self._fault(why)

    def _configure_blocking(self) -> None:
        """SDO configuration, each value read back (runs in the bus thread)."""
        node, c, k = self.node, self.cfg, self.k
        try:
            devtype = node.sdo[0x1000].raw
        except Exception as exc:
            raise DeviceError(self.name, f"SDO read of device type 0x1000 failed: {exc}") from exc
        if devtype & 0xFFFF != PROFILE_402:
            raise DeviceError(self.name, f"device type 0x{devtype:08X} is not a CiA 402 drive")
        vmax = c.max_speed if c.max_speed is not None else self.spec.max_speed
        amax = c.max_accel if c.max_accel is not None else DRIVE_ACCEL_HEADROOM * (self.spec.max_accel or 250.0)
        per_ms = self.period_s * 1000.0
        settings = [
            ((0x6060, None), cia402.MODE_CSP, "modes of operation"),
            ((0x60C2, 1), int(round(min(per_ms, 255))), "interpolation time period value"),
            ((0x60C2, 2), -3, "interpolation time index"),
            ((0x607D, 1), int(math.floor(self.spec.min * k)), "software position limit min"),
            ((0x607D, 2), int(math.ceil(self.spec.max * k)), "software position limit max"),
            ((0x607F, None), int(round(vmax * k)), "max profile velocity"),
            ((0x6083, None), int(round(amax * k)), "profile acceleration"),
            ((0x6065, None), int(round(c.following_error_window * k)), "following error window"),
            ((0x6066, None), c.following_error_time_ms, "following error time out"),
            ((0x1017, None), c.heartbeat_ms, "producer heartbeat time"),
            ((0x1016, 1), (c.bus.master_node_id << 16) | c.bus.master_heartbeat_consumer_ms, "consumer heartbeat time"),
            ((0x6007, None), c.comm_loss_option, "abort connection option code"),
            ((0x605A, None), c.quick_stop_option, "quick stop option code"),
            ((0x605E, None), c.fault_reaction_option, "fault reaction option code"),
        ]
        for (idx, sub), value, what in settings:
            var = node.sdo[idx] if sub is None else node.sdo[idx][sub]
            where = f"0x{idx:04X}" + ("" if sub is None else f":{sub}")
            try:
                var.raw = value
                back = var.raw
            except Exception as exc:
                raise DeviceError(self.name, f"SDO {where} {what}: {exc}") from exc
            if back != value:
                raise DeviceError(self.name, f"SDO {where} {what} reads back {back}, wrote {value}")
        try:
            rx = node.rpdo[1]
            rx.clear()
            rx.add_variable(0x6040)
            rx.add_variable(0x607A)
            rx.cob_id = 0x200 + self.cfg.node_id
            rx.trans_type = 255
            rx.enabled = True
            node.rpdo.save()
            tx = node.tpdo[1]
            tx.clear()
            tx.add_variable(0x6041)
            tx.add_variable(0x6064)
            tx.cob_id = 0x180 + self.cfg.node_id
            tx.trans_type = 255
            tx.event_timer = c.tpdo_period_ms
            tx.enabled = True
            node.tpdo.save()
        except Exception as exc:
            raise DeviceError(self.name, f"PDO mapping failed: {exc}") from exc
        tx.add_callback(self._on_tpdo)

    # -- running ----------------------------------------------------------------------
    def _send(self, controlword: int, target_counts: int) -> None:
        rx = self.node.rpdo[1]
        rx["Controlword"].raw = controlword
        rx["Target position"].raw = target_counts
        rx.transmit()

    def _drive_state(self) -> State:
        return cia402.decode_status(self._last_tpdo()[0])

    async def _walk(self, path: dict, goal: State, timeout: float) -> None:
        """Drive the power state machine to ``goal`` by ``path``, one awaited step at a time."""
        try:
            async with asyncio.timeout(timeout):
                while (state := self._drive_state()) is not goal:
                    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                        code = self.emcy[-1][0] if self.emcy else None
                        why = f"drive is in {state.value}" + (f" (EMCY 0x{code:04X})" if code else "")
                        if self._state is not DeviceState.FAULT:
                            # a drive that faulted while the axis did not know (an EMCY during
                            # its reset): the axis faults, so that an acknowledge resets the drive
                            self._fault(why)
                        raise DeviceError(self.name, why + ": acknowledge the fault first")
                    cmd = path.get(state)
                    self._status_changed.clear()
                    if cmd is not None:
                        self._send(cmd.value, int(round(self._last_tpdo()[1] * self.k)))
                    await self._status_changed.wait()
        except TimeoutError as exc:
            raise DeviceTimeout(
                self.name, f"did not reach {goal.value} within {timeout:g} s (stuck in {self._drive_state().value})"
            ) from exc

    async def activate(self) -> None:
        """Walk the power state machine to Operation Enabled."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE)
        if self._state is DeviceState.ACTIVE:
            return
        await self._walk(cia402.PATH_TO_ENABLED, State.OPERATION_ENABLED, self.cfg.enable_timeout_s)
        self._set_state(DeviceState.ACTIVE)

    def command(self, setpoint: float) -> None:
        """The setpoint by RPDO; the drive takes it at the cycle's SYNC."""
        self._require(DeviceState.ACTIVE)
        self._guard(setpoint)
        self._send(Command.ENABLE_OPERATION.value, int(round(setpoint * self.k)))

    def actual(self) -> tuple[float, float]:
        """The last TPDO's position and its arrival time."""
        self._require(DeviceState.INACTIVE, DeviceState.ACTIVE, DeviceState.FAULT)
        _sw, pos, t = self._last_tpdo()
        return pos, t

    @property
    def healthy(self) -> tuple[bool, str]:
        """The drive's heartbeat, NMT state, TPDO age and (enabled) statusword all in order."""
        if self._state is DeviceState.FAULT:
            return False, self.fault_reason or "fault"
        now = time.monotonic()
        if self.t_heartbeat is None or now - self.t_heartbeat > self.cfg.max_heartbeat_age_ms / 1000.0:
            age = "never seen" if self.t_heartbeat is None else f"{(now - self.t_heartbeat) * 1e3:.0f} ms old"
            return False, f"drive heartbeat lost ({age})"
        if self.nmt_reported != 0x05:
            return False, f"drive reports NMT state {self.nmt_reported}, not operational"
        if self.t_tpdo is None or now - self.t_tpdo > self.max_tpdo_age:
            return False, f"no TPDO for {(now - (self.t_tpdo or 0.0)) * 1e3:.0f} ms (statusword and position are stale)"
        if self._state is DeviceState.ACTIVE:
            why = self._status_problem(self._last_tpdo()[0])  # t_tpdo is set: so is the statusword
            if why:
                return False, why
        return True, ""

    async def reset_fault(self) -> None:
        """The operator's acknowledgement: a fault reset (rising edge of controlword bit 7);
        the axis comes back INACTIVE (disabled), never moving."""
        if self.node is None:
            raise DeviceError(self.name, "not connected")
        pos = int(round((self.position or 0.0) * self.k))
        self._status_changed.clear()
        self._send(Command.DISABLE_VOLTAGE.value, pos)  # bit 7 low first: the reset is its rising edge
        self._send(Command.FAULT_RESET.value, pos)
        try:
            async with asyncio.timeout(self.cfg.enable_timeout_s):
                while self._drive_state() in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                    self._status_changed.clear()
                    await self._status_changed.wait()
        except TimeoutError as exc:
            raise DeviceTimeout(self.name, "fault reset not accepted: the cause is still present") from exc
        await self._walk(
            {s: Command.DISABLE_VOLTAGE for s in State if s is not State.SWITCH_ON_DISABLED},
            State.SWITCH_ON_DISABLED,
            self.cfg.enable_timeout_s,
        )  # disabled, confirmed
        self.emcy.clear()
        self.fault_reason = None
        self._set_state(DeviceState.INACTIVE)
        if self._drive_state() in (State.FAULT, State.FAULT_REACTION_ACTIVE):  # faulted again meanwhile
            self._fault(f"drive faulted again during its reset ({self._drive_state().value})")
            raise DeviceError(self.name, "the drive faulted again during its reset: acknowledge again")

    async def deactivate(self) -> None:
        """Walk the power state machine back to Switched On (disabled, holding)."""
        if self._state is not DeviceState.ACTIVE:
            return
        self._set_state(DeviceState.INACTIVE)
        try:
            await self._walk(cia402.PATH_TO_DISABLED, State.SWITCHED_ON, self.cfg.enable_timeout_s)
        except DeviceError as exc:
            self._fault(f"disable failed: {exc}")
            raise

    async def _teardown(self) -> None:
        await stop_task(self._monitor)
        self._monitor = None
        if self.node is not None and self.bus is not None:
            net = self.bus.network
            for cob, cb in self._subs:
                try:
                    net.unsubscribe(cob, cb)
                except (KeyError, ValueError):
                    pass
            self._subs.clear()
            tx = self.node.tpdo[1]
            tx.callbacks.clear()
            if tx.cob_id is not None and self._loop is not None:
                try:
                    net.unsubscribe(tx.cob_id, tx.on_message)
                except (KeyError, ValueError):
                    pass
            try:
                if self.bus.connected:
                    self.node.nmt.send_command(0x80)  # back to pre-operational: no PDOs
            except Exception:
                pass
            if self.cfg.node_id in net.nodes:
                del net[self.cfg.node_id]
            self.node = None
        if self.bus is not None:
            bus, self.bus = self.bus, None
            await bus.release()

    async def close(self) -> None:
        """Disable if enabled, unsubscribe, back to pre-operational, release the bus."""
        if self._state is DeviceState.ACTIVE:
            try:
                await self.deactivate()
            except Exception:  # closing must not fail; the drive's heartbeat consumer stops it
                pass
        await self._teardown()
        self._set_state(DeviceState.CLOSED)
