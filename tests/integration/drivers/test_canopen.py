"""The real CANopen CiA 402 driver against simulated drives (canopen LocalNodes) on python-can's
virtual bus: start-up, the state machine, following a trajectory, faults, heartbeats, TPDOs, EMCY."""

from __future__ import annotations

import asyncio
import itertools
import os
import threading
import time
import tomllib

import canopen
import pytest

from drivers.motion import cia402
from drivers.motion.canopen_axis import Cia402Axis
from drivers.registry import DeviceContext
from niuts_daemon.config import ConfigError, parse_config
from niuts_daemon.devices import axis_spec
from niuts_daemon.errors import DeviceError
from niuts_daemon.robot import five_dof
from simroom.devices.cia402_drive import SimCia402Drive
from simroom.devices.realtime import raise_threads
from tests.paths import DEFAULT_CONFIG


def _build(cls, cfg, axis, ctx):
    """The axis backend ``cls`` for ``axis``, built as the service builds it: its own model and a spec."""
    return cls(axis.drive, axis_spec(cfg, axis), ctx)


K = 1500.83  # counts/mm (Table 2: 666.3 nm per pulse)
_chan = itertools.count()


#: heartbeat timings for the tests of other behaviours, which run at normal scheduling on a loaded
#: machine: 20 ms heartbeats, 200 ms consumer times, TPDOs up to 150 ms old (the defaults, 10 ms
#: and 25/30 ms, are what test_heartbeats_at_10_ms_... runs, at real-time scheduling). At 100 ms
#: and 60 ms, a CI run failed here with a TPDO 64 ms old; beside a busy loop, 2 runs in 4 did
#: ("no TPDO for 64 ms", "EMCY 0x8130": the test's own loop, the master, starved)
RELAXED = {"heartbeat_ms": 20, "max_heartbeat_age_ms": 200.0}
RELAXED_BUS = {"master_heartbeat_consumer_ms": 200}
RELAXED_STATUS_AGE_MS = 150.0


def _config(channel: str, tight: bool = False, **bus_kw):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["robot"] = five_dof.robot().model_dump()
    bus = {"interface": "virtual", "channel": channel, **({} if tight else RELAXED_BUS), **bus_kw}
    d["motion"]["axes"] = [
        {
            "joint": j,
            "max_status_age_ms": 60.0 if tight else RELAXED_STATUS_AGE_MS,
            "drive": {
                "backend": "cia402",
                "bus": bus,
                "node_id": 2 + i,
                "counts_per_unit": K,
                **({} if tight else RELAXED),
            },
        }
        for i, j in enumerate(["J1", "J2", "J3", "J4", "J5"])
    ]
    return parse_config(d)


class Room:
    """Simulated drives on their own network (their own python-can bus on the virtual channel)."""

    def __init__(self, channel: str):
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=channel)
        self.drives: dict[int, SimCia402Drive] = {}

    def add(self, node_id: int, **kw) -> SimCia402Drive:
        d = self.drives[node_id] = SimCia402Drive(self.net, node_id, **kw)
        return d.start()

    def close(self):
        for d in self.drives.values():
            d.stop()
        self.net.disconnect()


@pytest.fixture
def room():
    ch = f"niuts-test-{next(_chan)}"
    r = Room(ch)
    r.channel = ch
    yield r
    r.close()


async def _axis(room, joint="J2", node_id=3, tight: bool = False, **drive_kw):
    cfg = _config(room.channel, tight)
    room.add(node_id, **drive_kw)
    ctx = DeviceContext()
    ax = _build(Cia402Axis, cfg, next(a for a in cfg.motion.axes if a.joint == joint), ctx)
    await ax.connect()
    return ctx, ax


async def _beating(ctx, aw):
    """``aw`` while the master's heartbeat goes on every 10 ms, as the running cycle's does (the
    drives' consumer time is 30 ms: a walk of the state machine takes longer than that)."""
    task = asyncio.ensure_future(aw)
    while not task.done():
        for h in ctx.alive_hooks:
            h()
        await asyncio.wait({task}, timeout=0.01)
    return task.result()


async def _cycles(ctx, seconds: float, period: float = 1 / 30, each=None):
    """The control cycle's part: setpoints, then SYNC and heartbeat, every period, and the
    master's heartbeat alone every 10 ms in between (the cycle's alive hooks while it waits)."""
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        if each is not None:
            each(time.monotonic() - t0)
        for h in ctx.cycle_hooks:
            h()
        k += 1
        while (left := t0 + k * period - time.monotonic()) > 0:
            await asyncio.sleep(min(0.01, left))
            for h in ctx.alive_hooks:
                h()


async def test_start_up_verifies_the_configuration_and_reaches_operation_enabled(room):
    ctx, ax = await _axis(room)
    sim = room.drives[3]
    try:
        assert ax.state.value == "inactive"
        # written by SDO and read back: mode, limits, heartbeats, reactions
        assert sim.node.sdo[0x6060].raw == cia402.MODE_CSP
        assert sim.node.sdo[0x607D][2].raw == int(100 * K) + 1 or sim.node.sdo[0x607D][2].raw == pytest.approx(
            100 * K, abs=1
        )
        assert sim.node.sdo[0x1016][1].raw == (127 << 16) | 200  # the master (127) within 200 ms
        assert sim.node.sdo[0x1017].raw == 20  # its own heartbeat every 20 ms
        assert sim.node.sdo[0x6007].raw == 1 and sim.node.sdo[0x605A].raw == 2
        assert sim.node.sdo[0x1800][5].raw == 10  # TPDO event timer
        assert cia402.decode_status(ax.statusword) is cia402.State.SWITCH_ON_DISABLED
        await _beating(ctx, ax.activate())
        assert ax.state.value == "active"
        assert sim.state is cia402.State.OPERATION_ENABLED
        ok, why = ax.healthy
        assert ok, why
    finally:
        await ax.close()
    assert sim.state is not cia402.State.OPERATION_ENABLED  # closing disabled the drive


async def test_the_drives_acceleration_limit_leaves_the_servo_room_to_spare(room):
    """Unset, the drive's acceleration limit (0x6083) is twice the servo's own (the joint's
    max_accel): a drive held to the servo's limit follows a catch-up only by lagging (1.6-2.0
    mm, against a 2 mm following error window). Set, it is what is set."""
    cfg = _config(room.channel)
    d = cfg.model_dump(mode="json")
    d["robot"]["joints"][1]["max_accel"] = 400.0
    room.add(3)
    axis = next(a for a in parse_config(d).motion.axes if a.joint == "J2")
    ax = _build(Cia402Axis, parse_config(d), axis, DeviceContext())
    await ax.connect()
    try:
        assert room.drives[3].node.sdo[0x6083].raw == round(800.0 * K)
    finally:
        await ax.close()


def test_a_drive_slower_than_its_servo_is_refused():
    d = _config("x").model_dump(mode="json")
    d["robot"]["joints"][0]["max_accel"] = 500.0
    d["motion"]["axes"][0]["drive"]["max_accel"] = 300.0
    with pytest.raises(ConfigError, match="J1: the drive's max_accel 300 is below the servo's 500"):
        parse_config(d)


async def test_follows_a_trajectory_by_pdo_within_its_speed_limit(room):
    ctx, ax = await _axis(room)
    try:
        await _cycles(ctx, 0.1)
        await _beating(ctx, ax.activate())
        path = lambda t: 10.0 * min(t, 1.0)  # 10 mm in 1 s: inside 45.2 mm/s  # noqa: E731
        errs = []

        def each(t):
            ax.command(path(t))
            pos, _ = ax.actual()
            errs.append(abs(pos - path(max(0.0, t - 0.1))))

        await _cycles(ctx, 1.5, each=each)
        pos, t = ax.actual()
        assert pos == pytest.approx(10.0, abs=0.05)
        assert time.monotonic() - t < 0.25  # fresh TPDOs (the drive sends them every SYNC)
        assert max(errs[10:]) < 1.0  # lag of the interpolation, not a runaway
        # a step far beyond the speed limit: the axis moves at 45.2 mm/s at most, falls behind
        # its demand, and the drive's following error check (0x6065/0x6066) faults it
        ax.command(40.0)
        await _cycles(ctx, 0.2)
        pos, _ = ax.actual()
        assert 10.5 < pos < 10.0 + 45.2 * 0.25
        assert ax.state.value == "fault" and "following error" in ax.fault_reason
        assert cia402.EMCY_FOLLOWING_ERROR in room.drives[3].emcy_sent
    finally:
        await ax.close()


async def test_a_drive_found_in_fault_by_the_enable_faults_the_axis_so_an_acknowledge_resets_it(room):
    """The drive faulted while the axis did not know: its EMCY came while the axis was still in
    FAULT during its reset (heartbeat consumers firing in a stall), and the axis came back
    INACTIVE with the drive in FAULT. The enable then refused ('acknowledge the fault first')
    while nothing was latched to acknowledge: following could never resume. Now the enable
    faults the axis, and the acknowledge's reset brings it back."""
    ctx, ax = await _axis(room)
    try:
        await _cycles(ctx, 0.05)
        ax._emcy_in_loop = lambda code, desc, register: None  # the EMCY lost in the reset's window
        room.drives[3].inject_fault(cia402.EMCY_OVERCURRENT)
        await _cycles(ctx, 0.1)
        assert ax.state.value == "inactive"
        with pytest.raises(DeviceError, match="acknowledge the fault first"):
            await _beating(ctx, ax.activate())
        assert ax.state.value == "fault" and "drive is in fault" in ax.fault_reason
        await _beating(ctx, ax.reset_fault())
        await _beating(ctx, ax.activate())
        assert ax.state.value == "active" and ax.healthy[0]
    finally:
        await ax.close()


async def test_drive_fault_and_emcy_fault_the_axis_until_reset(room):
    ctx, ax = await _axis(room)
    try:
        await _cycles(ctx, 0.05)
        await _beating(ctx, ax.activate())
        room.drives[3].inject_fault(cia402.EMCY_OVERCURRENT)
        await _cycles(ctx, 0.1)
        assert ax.state.value == "fault"
        ok, why = ax.healthy
        assert not ok and "0x2310" in why
        with pytest.raises(DeviceError):
            ax.command(1.0)
        await _beating(ctx, ax.reset_fault())
        assert ax.state.value == "inactive"  # acknowledged: not moving, not enabled
        await _beating(ctx, ax.activate())
        assert ax.healthy[0]
    finally:
        await ax.close()


class _realtime:
    """The 10 ms heartbeats at real-time scheduling, as on the treatment PC: the CAN listeners
    (both buses') at SCHED_FIFO 20 and the loop, which sends the master's heartbeat, at 10 (FIFO 50
    under systemd); the simulated drive, standing for firmware, is made with ``fifo=20``. On a
    loaded 2-core machine a 10 ms Python thread at normal scheduling sees gaps of 30-60 ms, which the
    30 ms consumer times would (rightly) call lost. Where it is not allowed, nothing changes."""

    def __init__(self):
        raise_threads(20, ("Notifier for bus",))
        self.main = threading.main_thread().native_id
        try:
            os.sched_setscheduler(self.main, os.SCHED_FIFO, os.sched_param(10))
        except OSError:
            pass

    def close(self) -> None:
        os.sched_setscheduler(self.main, os.SCHED_OTHER, os.sched_param(0))


@pytest.mark.parametrize("data", [b"", b"\x10\x81", bytes(7)])
async def test_a_short_emcy_is_a_named_fault_that_turns_power_off(room, data):
    # the canopen library's parser raises on it and its listener drops it: the driver checks the frame first
    ctx, ax = await _axis(room, fifo=20)
    rt = _realtime()
    offs: list[str] = []
    faults: list[str] = []
    ax.set_fast_off(offs.append)
    ax.set_fault_handler(lambda dev, why: faults.append(why))
    try:
        await _cycles(ctx, 0.05)
        await _beating(ctx, ax.activate())
        room.drives[3].send_raw_emcy(data)
        await _cycles(ctx, 0.1)
        assert ax.state.value == "fault"
        assert f"EMCY of {len(data)} bytes" in ax.fault_reason and "CiA 301 EMCY has 8" in ax.fault_reason
        assert len(offs) == 1 and "EMCY of" in offs[0]  # off from the listener's thread, before the loop saw it
        assert faults and "EMCY of" in faults[0]
        room.drives[3].inject_fault(cia402.EMCY_OVERCURRENT)  # the bus is still heard: a real EMCY still parses
        await _cycles(ctx, 0.1)
        assert any(code == cia402.EMCY_OVERCURRENT for code, _ in ax.emcy)
    finally:
        rt.close()
        await ax.close()


async def test_heartbeats_at_10_ms_with_a_30_ms_consumer_do_not_fault_a_running_axis(room):
    # the defaults: drive heartbeat 10 ms (the master's limit 25 ms), master heartbeat 10 ms (the drive's 30 ms).
    # The drive stands for firmware and the CAN listeners for real-time threads: at SCHED_FIFO where allowed
    # (on a loaded 2-core machine a 10 ms Python thread at normal scheduling sees gaps of 30-60 ms)
    ctx, ax = await _axis(room, tight=True, fifo=20)
    rt = _realtime()
    bus = _config(room.channel, tight=True).motion.axes[1].drive.bus
    assert room.drives[3].node.sdo[0x1016][1].raw == (127 << 16) | 30  # written: the master (127) within 30 ms
    assert room.drives[3].node.sdo[0x1017].raw == 10  # its own heartbeat every 10 ms
    assert (bus.master_heartbeat_ms, bus.master_heartbeat_consumer_ms) == (10.0, 30)
    assert (ax.cfg.heartbeat_ms, ax.cfg.max_heartbeat_age_ms) == (10, 25.0)
    try:
        await _cycles(ctx, 0.05)
        await _beating(ctx, ax.activate())
        await _cycles(ctx, 1.5, each=lambda t: ax.command(min(1.0, t)))
        assert ax.state.value == "active", ax.fault_reason
        assert cia402.EMCY_HEARTBEAT not in room.drives[3].emcy_sent
    finally:
        rt.close()
        await ax.close()


async def test_a_hung_cycle_stops_the_heartbeat_and_the_drive_stops_itself(room):
    ctx, ax = await _axis(room)
    sim = room.drives[3]
    try:
        await _cycles(ctx, 0.1)
        await _beating(ctx, ax.activate())
        await _cycles(ctx, 0.1, each=lambda t: ax.command(min(1.0, 10 * t)))
        t_hang = time.monotonic()
        await asyncio.sleep(0.5)  # no end_cycle: no master heartbeat (the drive's consumer time: 200 ms)
        assert cia402.EMCY_HEARTBEAT in sim.emcy_sent
        assert sim.state in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE)
        assert ax.state.value == "fault" and "0x8130" in ax.fault_reason
        assert time.monotonic() - t_hang < 1.0
    finally:
        await ax.close()


async def test_lost_drive_heartbeat_and_silent_tpdos_are_seen_by_the_driver(room):
    ctx, ax = await _axis(room)
    sim = room.drives[3]
    try:
        await _cycles(ctx, 0.05)
        await _beating(ctx, ax.activate())
        sim.tpdo_muted = True
        await _cycles(ctx, 0.4)  # TPDOs may be 150 ms old
        ok, why = ax.healthy
        assert not ok and "TPDO" in why
        assert ax.state.value == "fault" and "TPDO" in ax.fault_reason  # latched by the driver's own watch
        sim.tpdo_muted = False
        await _cycles(ctx, 0.05)
        await _beating(ctx, ax.reset_fault())
        await _beating(ctx, ax.activate())
        assert ax.healthy[0]
        sim.mute_heartbeat()
        await _cycles(ctx, 0.45)  # its heartbeat may be 200 ms old
        ok, why = ax.healthy
        assert not ok and "heartbeat" in why and ax.state.value == "fault"
    finally:
        await ax.close()


async def test_a_drive_that_does_not_keep_its_configuration_is_refused(room):
    cfg = _config(room.channel)
    sim = room.add(3)
    sim.misreport[(0x6007, 0)] = 0  # reads back "no reaction to a lost heartbeat"
    ctx = DeviceContext()
    ax = _build(Cia402Axis, cfg, cfg.motion.axes[1], ctx)
    with pytest.raises(DeviceError, match=r"0x6007 abort connection option code reads back 0, wrote 1"):
        await ax.connect()
    await ax.close()


def test_the_drive_reads_its_configuration_as_the_last_write_left_it(room):
    """The simulated drive keeps its configuration objects decoded (its loop reads them every
    tick): a write from the master's side, by SDO over the bus, is what it reads next."""
    sim = room.add(3)
    master = canopen.Network()
    master.connect(interface="virtual", channel=room.channel)
    try:
        node = master.add_node(3, str(cia402.EDS_PATH))
        before = sim._sdo(0x607F)  # read once: kept
        node.sdo[0x607F].raw = before + 1234
        assert sim._sdo(0x607F) == before + 1234
        sim._sdo(0x607D, 2)  # a record's sub-index, read (kept), then written
        node.sdo[0x607D][2].raw = 4321
        assert sim._sdo(0x607D, 2) == 4321
        sim.misreport[(0x607F, 0)] = 7  # the test knob still wins over what is kept
        assert sim._sdo(0x607F) == 7 and node.sdo[0x607F].raw == 7
        assert sim._sdo(0x6064) == sim.position  # a live object is computed on every read
    finally:
        master.disconnect()


async def test_no_drive_on_the_bus_is_a_clear_error(room):
    cfg = _config(room.channel)
    ctx = DeviceContext()
    ax = _build(Cia402Axis, cfg, cfg.motion.axes[1], ctx)
    with pytest.raises(DeviceError, match="no boot-up message"):
        await ax.connect()
    await ax.close()


def test_state_machine_tables_reach_operation_enabled_from_every_state():
    for start in cia402.State:
        s, steps = start, 0
        while s is not cia402.State.OPERATION_ENABLED and steps < 6:
            cmd = cia402.PATH_TO_ENABLED[s]
            if cmd is None:
                break
            s = cia402.TRANSITIONS[(s, cmd)]
            assert cia402.decode_status(cia402.STATUS_BITS[s]) is s
            steps += 1
        if start not in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE, cia402.State.NOT_READY_TO_SWITCH_ON):
            assert s is cia402.State.OPERATION_ENABLED, start
    assert cia402.decode_control(0x0080, 0x0000) is cia402.Command.FAULT_RESET
    assert cia402.decode_control(0x0080, 0x0080) is None  # held, not an edge


async def test_across_processes_through_an_slcan_adapter_on_a_pty():
    """The drives in another process behind a simulated Lawicel adapter: python-can's own
    slcan interface opens the pty like a real USB-CAN adapter."""
    import json
    import subprocess
    import sys

    from tests.paths import REPO

    proc = subprocess.Popen(
        [sys.executable, "-m", "simroom.devices.can_drives", "--nodes", "3"],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        info = json.loads(proc.stdout.readline())
        d = tomllib.loads(DEFAULT_CONFIG.read_text())
        d["robot"] = five_dof.robot().model_dump()
        bus = {"interface": "slcan", "channel": info["slcan"], "options": {"sleep_after_open": 0}, **RELAXED_BUS}
        d["motion"]["axes"] = [
            {
                "joint": j,
                "drive": {"backend": "cia402", "bus": bus, "node_id": 2 + i, "counts_per_unit": K, **RELAXED},
            }
            for i, j in enumerate(["J1", "J2", "J3", "J4", "J5"])
        ]
        cfg = parse_config(d)
        ctx = DeviceContext()
        ax = _build(Cia402Axis, cfg, cfg.motion.axes[1], ctx)
        await ax.connect()
        try:
            await _cycles(ctx, 0.1)
            await _beating(ctx, ax.activate())
            await _cycles(ctx, 1.0, each=lambda t: ax.command(min(5.0, 10.0 * t)))
            await _cycles(ctx, 0.3, each=lambda t: ax.command(5.0))
            pos, _ = ax.actual()
            assert pos == pytest.approx(5.0, abs=0.01)
            proc.stdin.write("position 3\n")
            proc.stdin.flush()
            other_side = json.loads(proc.stdout.readline())
            assert (
                other_side["position"] == pytest.approx(5.0 * K, abs=2) and other_side["state"] == "operation enabled"
            )
            proc.stdin.write("fault 3\n")
            proc.stdin.flush()
            await _cycles(ctx, 0.2)
            assert ax.state.value == "fault" and "EMCY" in ax.fault_reason
        finally:
            await ax.close()
    finally:
        proc.stdin.close()
        proc.wait(timeout=10)
    assert proc.returncode == 0


def test_slcan_codec_and_a_garbage_command_is_refused():
    import can

    from simroom.devices.slcan_bridge import decode, encode

    m = can.Message(arbitration_id=0x183, data=bytes([0x37, 0x16, 1, 2, 3, 4]), is_extended_id=False)
    line = encode(m)
    assert line == b"t1836371601020304\r"
    back = decode(line.decode().strip())
    assert back.arbitration_id == 0x183 and bytes(back.data) == bytes(m.data)
    for bad in ("t18", "t1839", "t183201", "tFFF1GG", "t8002AABB"):
        with pytest.raises(ValueError):
            decode(bad)
