"""A simulated CiA 402 position drive: a ``canopen`` LocalNode with its own object dictionary
(``niuts_cia402.eds``), the CiA 402 state machine (the tables of :mod:`.cia402`), axis dynamics
(speed and acceleration limits, following error), and fault knobs for tests.

It speaks CANopen on whatever python-can bus its network is connected to: python-can's
``virtual`` bus in-process, or a real adapter. What it implements:

* NMT (boot-up, pre-operational, operational, stopped) and the heartbeat producer (0x1017), by
  the canopen library's NmtSlave; SDO server for every object of the EDS.
* RPDO1 and TPDO1 as configured in 0x1400/0x1600 and 0x1800/0x1A00 (the master may remap them
  by SDO; they take effect on entering OPERATIONAL); TPDO1 sent every event-timer period.
* Cyclic synchronous position (mode 8): a target received by RPDO is taken at the next SYNC
  and reached by linear interpolation over the interpolation time period (0x60C2); profile
  position (mode 1) goes straight to the target at the profile speed.
* Axis dynamics at ``tick_s``: speed up to 0x607F, acceleration up to 0x6083 (counts/s,
  counts/s^2); software position limits 0x607D (the demand is clamped, statusword bit 11);
  following error window and time 0x6065/0x6066 -> fault, EMCY 0x8611.
* The heartbeat consumer 0x1016: when the master's heartbeat is not seen for the configured
  time, EMCY 0x8130 and the reaction of 0x6007 (1 fault, 2 disable voltage, 3 quick stop).
* Fault reaction (0x605E) and quick stop (0x605A): the axis decelerates to a stop.

Knobs: :meth:`inject_fault`, :attr:`tpdo_muted`, :meth:`mute_heartbeat`, :meth:`send_raw_emcy`,
:meth:`unplug`.
"""

from __future__ import annotations

import math
import struct
import threading
import time

import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoVariable

from drivers.motion import cia402
from drivers.motion.cia402 import Command, State
from simroom.devices.realtime import raise_threads

EDS = cia402.EDS_PATH

_FMT = {1: "?", 2: "b", 3: "h", 4: "i", 5: "B", 6: "H", 7: "I"}  # CANopen data type -> struct
#: the objects whose value the drive computes on every read (:meth:`SimCia402Drive._on_read`)
_LIVE = frozenset({0x6041, 0x6064, 0x6061, 0x603F, 0x1001, 0x60F4})


def _fmt(od: ODVariable) -> str:
    if od.data_type is None:
        raise KeyError(f"0x{od.index:04X}:{od.subindex:02X} has no data type")
    return "<" + _FMT[od.data_type]


def _raw_int(var: SdoVariable) -> int:
    """The value of an integer object as the SDO server reads it (every object this drive reads as a
    number is an integer type in the EDS)."""
    raw = var.raw
    if not isinstance(raw, int):
        raise TypeError(f"0x{var.index:04X}:{var.subindex:02X} is not an integer object: {raw!r}")
    return raw


class SimCia402Drive:
    """One simulated drive on ``network`` (a connected :class:`canopen.Network`)."""

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        *,
        position: int = 0,
        tick_s: float = 0.002,
        max_speed: int = 0,
        max_accel: int = 0,
        name: str | None = None,
        fifo: int = 0,
    ):
        self.name = name or f"drive {node_id}"
        self._node_id = node_id
        self.fifo = fifo  # SCHED_FIFO priority of its threads (0: as they are): simroom.devices.realtime
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(EDS), node_id))
        self.network = network
        network.add_node(self.node)
        self.tick_s = tick_s
        self._lock = threading.RLock()
        self.state = State.SWITCH_ON_DISABLED
        self.pos = float(position)  # counts
        self.vel = 0.0
        self.demand = float(position)
        self._target = position  # last received 0x607A
        self._interp_from = float(position)
        self._interp_to = float(position)
        self._interp_t0 = 0.0
        self._controlword = 0
        self.error_code = 0
        self._fe_since: float | None = None
        self._limit_active = False
        self._hb_seen: float | None = None
        self._hb_lost = False
        self.tpdo_muted = False
        self._unplugged = False
        self._tpdo_next = 0.0
        self._rpdo_cob: int | None = None
        self.emcy_sent: list[int] = []
        self.misreport: dict[tuple[int, int], int] = {}  # knob: (index, sub) -> the value SDO reads return
        self._od_cache: dict[tuple[int, int], int] = {}  # (index, sub) -> value: see _sdo
        if max_speed:
            self.node.sdo[0x607F].raw = max_speed
        if max_accel:
            self.node.sdo[0x6083].raw = max_accel
        self.node.add_read_callback(self._on_read)
        nmt = self.node.nmt
        start_heartbeat = nmt.start_heartbeat

        def start_heartbeat_rt(ms: int) -> None:  # every (re)start makes a new sender thread: raise each one
            start_heartbeat(ms)
            raise_threads(self.fifo, (f"Cyclic send task for 0x{0x700 + node_id:X}",))

        nmt.start_heartbeat = start_heartbeat_rt  # type: ignore[method-assign, assignment]
        self.node.add_write_callback(self._on_write)
        network.subscribe(0x80, self._on_sync)
        network.subscribe(0, self._on_nmt)
        self._hb_sub: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-cia402-{node_id}", daemon=True)

    def _sdo(self, index: int, subindex: int | None = None) -> int:
        """The integer value of object ``index`` (a variable), or of its ``subindex`` (an array or
        record), read through the node's own SDO server (so the read callbacks apply).

        The drive's loop reads a dozen objects every 2 ms tick; through the SDO server that was
        8 % of a core a drive, beside the daemon. Objects the read callbacks do not compute
        (its configuration) are kept decoded after the first read, and every write puts its new
        value there (:meth:`_on_write`, which the node calls before it stores the data), both
        under the drive's lock, so a read never keeps a value a write has replaced."""
        key = (index, 0 if subindex is None else subindex)
        if key in self.misreport:
            return self.misreport[key]
        with self._lock:
            v = self._od_cache.get(key)
            if v is not None:
                return v
            obj = self.node.sdo[index]
            if subindex is None:
                if not isinstance(obj, SdoVariable):
                    raise TypeError(f"0x{index:04X} is an array or record: name the sub-index")
                var = obj
            elif isinstance(obj, SdoVariable):
                raise TypeError(f"0x{index:04X} is a variable: it has no sub-index {subindex}")
            else:
                var = obj[subindex]
            v = _raw_int(var)
            if index not in _LIVE and var.od.data_type in _FMT:
                self._od_cache[key] = v
            return v

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> SimCia402Drive:
        """Power on: boot-up message, pre-operational, then the dynamics thread."""
        self._boot()
        self._thread.start()
        raise_threads(self.fifo, (self._thread.name,))
        return self

    def _boot(self) -> None:
        self.node.nmt.send_command(129)  # INITIALISING: sends the boot-up message
        self.node.nmt.send_command(128)  # PRE-OPERATIONAL: starts the heartbeat (0x1017)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """After the library's NmtSlave took the command: a reset boots the node again (the
        NmtSlave alone would stay INITIALISING), and leaving OPERATIONAL while the axis is
        enabled is a loss of communication (0x6007)."""
        if self._unplugged or len(data) < 2 or data[1] not in (0, self.node.id):
            return
        cmd = data[0]
        if cmd in (129, 130):
            with self._lock:
                if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                    self.state = State.SWITCH_ON_DISABLED
            self._boot()
        elif cmd in (2, 128):
            with self._lock:
                if self.state is State.OPERATION_ENABLED:
                    self._comm_lost_reaction()

    def stop(self) -> None:
        """Stop the drive's thread."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        self.node.nmt.stop_heartbeat()
        self.network.unsubscribe(0x80, self._on_sync)
        self.network.unsubscribe(0, self._on_nmt)
        if self._rpdo_cob is not None:
            self.network.unsubscribe(self._rpdo_cob, self._on_rpdo)
        if self._hb_sub is not None:
            self.network.unsubscribe(self._hb_sub, self._on_master_heartbeat)

    # -- knobs --------------------------------------------------------------------------
    def inject_fault(self, code: int = cia402.EMCY_OVERCURRENT) -> None:
        """An internal drive fault (default: over-current): fault reaction, EMCY."""
        with self._lock:
            self._enter_fault(code)

    def mute_heartbeat(self, muted: bool = True) -> None:
        """Stop (or resume) the drive's heartbeat, as a broken cable would."""
        if muted:
            self.node.nmt.stop_heartbeat()
        else:
            self.node.nmt.start_heartbeat(self._sdo(0x1017))

    def send_raw_emcy(self, data: bytes) -> None:
        """Put ``data`` on the bus as this drive's EMCY frame, as it is (a broken drive's short
        or garbled emergency message: CiA 301 EMCY is 8 bytes)."""
        self.network.send_message(0x80 + self._node_id, data)

    def unplug(self) -> None:
        """The cable is pulled: the drive sends nothing more and hears nothing."""
        self._unplugged = True
        self.node.nmt.stop_heartbeat()

    @property
    def position(self) -> int:
        """The actual position, counts."""
        return int(round(self.pos))

    # -- object dictionary hooks (called from the bus's notifier thread) -----------------
    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        if (index, subindex) in self.misreport:
            return self.misreport[(index, subindex)]
        with self._lock:
            if index == 0x6041:
                return self._statusword()
            if index == 0x6064:
                return self.position
            if index == 0x6061:
                return self._mode()
            if index == 0x603F:
                return self.error_code
            if index == 0x1001:
                return 0x01 if self.error_code else 0x00
            if index == 0x60F4:
                return int(round(self.demand - self.pos))
        return None

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        self._act_on_write(index, subindex, od, data)  # raising, it refuses the write: nothing is stored
        with self._lock:  # the node stores the data after this call: what _sdo reads from now on
            if od.data_type in _FMT and len(data) == struct.calcsize(_fmt(od)):
                self._od_cache[(index, subindex)] = struct.unpack(_fmt(od), data)[0]
            else:
                self._od_cache.pop((index, subindex), None)

    def _act_on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        if self._unplugged:
            return
        if od.data_type not in _FMT:
            return  # not an integer object: none of the objects acted on below (all integers)
        value: int = struct.unpack(_fmt(od), data)[0]
        with self._lock:
            if index == 0x6040:
                self._on_controlword(value)
            elif index == 0x607A:
                self._target = value
                if self._mode() == cia402.MODE_PROFILE_POSITION:
                    self._interp_from, self._interp_to, self._interp_t0 = self.demand, float(value), time.monotonic()
            elif index == 0x1016 and subindex == 1:
                self._subscribe_heartbeat(value)

    def _mode(self) -> int:
        m = self._sdo(0x6060)
        return m if m in (cia402.MODE_PROFILE_POSITION, cia402.MODE_CSP) else 0

    def _on_controlword(self, word: int) -> None:
        cmd = cia402.decode_control(word, self._controlword)
        self._controlword = word
        if cmd is None:
            return
        if cmd is Command.FAULT_RESET:
            if self.state is State.FAULT:
                self.error_code = 0
                self._hb_lost = False
                self._fe_since = None
                self.node.emcy.reset()
                self.state = State.SWITCH_ON_DISABLED
            return
        new = cia402.TRANSITIONS.get((self.state, cmd))
        if new is None:
            return
        if new is State.OPERATION_ENABLED:  # start from where the axis is: no jump
            self.demand = self._interp_from = self._interp_to = self.pos
            self._target = self.position
        self.state = new

    def _statusword(self) -> int:
        w = cia402.STATUS_BITS[self.state] | cia402.SW_REMOTE
        if abs(self._target - self.pos) < 2 and abs(self.vel) < 1:
            w |= cia402.SW_TARGET_REACHED
        if self._limit_active:
            w |= cia402.SW_INTERNAL_LIMIT | cia402.SW_WARNING
        if self._fe_since is not None:
            w |= cia402.SW_FOLLOWING_ERROR
        return w

    # -- PDO, SYNC, heartbeat consumer --------------------------------------------------
    def _nmt_operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def _map(self, map_index: int) -> list[tuple[int, int, ODVariable]]:
        n = self._sdo(map_index, 0)
        out = []
        for s in range(1, n + 1):
            entry = self._sdo(map_index, s)
            idx, sub = entry >> 16, (entry >> 8) & 0xFF
            obj = self.node.object_dictionary[idx]
            od = obj if isinstance(obj, ODVariable) else obj[sub]
            out.append((idx, sub, od))
        return out

    def _enter_operational(self) -> None:
        cob = self._sdo(0x1400, 1) & 0x7FF
        if self._rpdo_cob is not None:
            self.network.unsubscribe(self._rpdo_cob, self._on_rpdo)
        self._rpdo_map = self._map(0x1600)
        self._tpdo_map = self._map(0x1A00)
        self._tpdo_cob = self._sdo(0x1800, 1) & 0x7FF
        self._tpdo_valid = not self._sdo(0x1800, 1) & 0x80000000
        self._tpdo_period = self._sdo(0x1800, 5) / 1000.0
        self._rpdo_cob = cob
        self.network.subscribe(cob, self._on_rpdo)

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._unplugged or not self._nmt_operational():
            return
        off = 0
        for idx, sub, od in self._rpdo_map:
            size = len(od) // 8
            self.node.set_data(idx, sub, bytes(data[off : off + size]))
            off += size

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._unplugged or not self._nmt_operational():
            return
        with self._lock:
            if self._mode() == cia402.MODE_CSP and self.state is State.OPERATION_ENABLED:
                self._interp_from, self._interp_to, self._interp_t0 = self.demand, float(self._target), time.monotonic()

    def _subscribe_heartbeat(self, value: int) -> None:
        if self._hb_sub is not None:
            self.network.unsubscribe(self._hb_sub, self._on_master_heartbeat)
            self._hb_sub = None
        master = (value >> 16) & 0x7F
        if master and value & 0xFFFF:
            self._hb_sub = 0x700 + master
            self._hb_seen = None
            self.network.subscribe(self._hb_sub, self._on_master_heartbeat)

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self._unplugged:
            self._hb_seen = time.monotonic()

    # -- the drive's own loop -----------------------------------------------------------
    def _enter_fault(self, code: int) -> None:
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.error_code = code
        self.state = State.FAULT_REACTION_ACTIVE
        self.emcy_sent.append(code)
        if not self._unplugged:
            self.node.emcy.send(code, 0x01)

    def _run(self) -> None:
        last = time.monotonic()
        was_operational = False
        while not self._stop.wait(self.tick_s):
            now = time.monotonic()
            dt = now - last
            last = now
            op = self._nmt_operational()
            if op and not was_operational:
                self._enter_operational()
            was_operational = op
            with self._lock:
                self._check_heartbeat(now)
                self._step(now, dt)
                send = (
                    op
                    and not self.tpdo_muted
                    and not self._unplugged
                    and self._tpdo_valid
                    and self._tpdo_period > 0
                    and now >= self._tpdo_next
                )
                if send:
                    self._tpdo_next = now + self._tpdo_period
                    payload = b"".join(
                        struct.pack(_fmt(od), self._tpdo_value(idx, od)) for idx, _s, od in self._tpdo_map
                    )
            if send:
                self.network.send_message(self._tpdo_cob, payload)

    def _tpdo_value(self, idx: int, od: ODVariable) -> int:
        v = self._on_read(idx, 0, od)
        return v if v is not None else self._sdo(idx)

    def _check_heartbeat(self, now: float) -> None:
        raw = self._sdo(0x1016, 1)
        period = (raw & 0xFFFF) / 1000.0
        if not period or self._hb_seen is None or self._hb_lost:
            return
        if now - self._hb_seen > period:
            self._hb_lost = True
            self.emcy_sent.append(cia402.EMCY_HEARTBEAT)
            if not self._unplugged:
                self.node.emcy.send(cia402.EMCY_HEARTBEAT, 0x11)
            self._comm_lost_reaction()

    def _comm_lost_reaction(self) -> None:
        option = self._sdo(0x6007)
        if option == 1:
            self._enter_fault(cia402.EMCY_HEARTBEAT)
        elif option == 2 and self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self.state = State.SWITCH_ON_DISABLED
        elif option == 3 and self.state is State.OPERATION_ENABLED:
            self.state = State.QUICK_STOP_ACTIVE

    def _step(self, now: float, dt: float) -> None:
        vmax = float(self._sdo(0x607F)) or 1e12
        amax = float(self._sdo(0x6083)) or 1e12
        moving = self.state is State.OPERATION_ENABLED
        if moving:
            period = self._sdo(0x60C2, 1) * 10.0 ** self._sdo(0x60C2, 2)
            if self._mode() == cia402.MODE_CSP and period > 0:
                f = min(1.0, (now - self._interp_t0) / period)
                d = self._interp_from + f * (self._interp_to - self._interp_from)
            else:
                d = self._interp_to
            lo, hi = self._sdo(0x607D, 1), self._sdo(0x607D, 2)
            self._limit_active = not lo <= d <= hi
            self.demand = min(max(d, lo), hi)
            v_want = (self.demand - self.pos) / max(dt, 1e-4)
        else:
            v_want = 0.0  # stopping: quick stop, fault reaction, disabled
            self.demand = self.pos
        v_want = max(-vmax, min(vmax, v_want))
        dv = max(-amax * dt, min(amax * dt, v_want - self.vel))
        self.vel += dv
        if not moving and self.state not in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self.vel = 0.0  # no torque: the brake holds
        self.pos += self.vel * dt
        if moving:
            window = self._sdo(0x6065)
            if window != 0xFFFFFFFF and abs(self.demand - self.pos) > window:
                self._fe_since = self._fe_since or now
                if now - self._fe_since > self._sdo(0x6066) / 1000.0:
                    self._enter_fault(cia402.EMCY_FOLLOWING_ERROR)
            else:
                self._fe_since = None
        if abs(self.vel) < 1e-6 or math.isclose(self.vel, 0.0):
            self.vel = 0.0
            if self.state is State.FAULT_REACTION_ACTIVE:
                self.state = State.FAULT
            elif self.state is State.QUICK_STOP_ACTIVE and self._sdo(0x605A) in (1, 2, 3):
                self.state = State.SWITCH_ON_DISABLED
