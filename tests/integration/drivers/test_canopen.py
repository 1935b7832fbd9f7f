"""The real CANopen CiA 402 driver against simulated drives (canopen LocalNodes) on python-can's
virtual bus: start-up, the state machine, following a trajectory, faults, heartbeats, TPDOs, EMCY."""

from __future__ import annotations

import asyncio
import itertools
import time
import tomllib

import canopen
import pytest

from drivers.motion import cia402
from drivers.motion.canopen_axis import Cia402Axis
from drivers.registry import DeviceContext
from niuts_daemon.config import parse_config
from niuts_daemon.devices import axis_spec
from niuts_daemon.errors import DeviceError
from niuts_daemon.robot import five_dof
from simroom.devices.cia402_drive import SimCia402Drive
from tests.paths import DEFAULT_CONFIG


def _build(cls, cfg, axis, ctx):
    """The axis backend ``cls`` for ``axis``, built as the service builds it: its own model and a spec."""
    return cls(axis.drive, axis_spec(cfg, axis), ctx)


K = 1500.83  # counts/mm (Table 2: 666.3 nm per pulse)
_chan = itertools.count()


def _config(channel: str, joints=("J2", "J3")):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["robot"] = five_dof.robot().model_dump()
    bus = {"interface": "virtual", "channel": channel}
    d["motion"]["axes"] = [
        {
            "joint": j,
            "max_status_age_ms": 60.0,
            "drive": {"backend": "cia402", "bus": bus, "node_id": 2 + i, "counts_per_unit": K},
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


async def _axis(room, joint="J2", node_id=3, **drive_kw):
    cfg = _config(room.channel)
    room.add(node_id, **drive_kw)
    ctx = DeviceContext()
    ax = _build(Cia402Axis, cfg, next(a for a in cfg.motion.axes if a.joint == joint), ctx)
    await ax.connect()
    return ctx, ax


async def _cycles(ctx, seconds: float, period: float = 1 / 30, each=None):
    """The control cycle's part: setpoints, then SYNC and heartbeat, every period."""
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        if each is not None:
            each(time.monotonic() - t0)
        for h in ctx.cycle_hooks:
            h()
        k += 1
        await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))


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
        assert sim.node.sdo[0x1016][1].raw == (127 << 16) | 100
        assert sim.node.sdo[0x6007].raw == 1 and sim.node.sdo[0x605A].raw == 2
        assert sim.node.sdo[0x1800][5].raw == 10  # TPDO event timer
        assert cia402.decode_status(ax.statusword) is cia402.State.SWITCH_ON_DISABLED
        await ax.activate()
        assert ax.state.value == "active"
        assert sim.state is cia402.State.OPERATION_ENABLED
        ok, why = ax.healthy
        assert ok, why
    finally:
        await ax.close()
    assert sim.state is not cia402.State.OPERATION_ENABLED  # closing disabled the drive


async def test_follows_a_trajectory_by_pdo_within_its_speed_limit(room):
    ctx, ax = await _axis(room)
    try:
        await _cycles(ctx, 0.1)
        await ax.activate()
        path = lambda t: 10.0 * min(t, 1.0)  # 10 mm in 1 s: inside 45.2 mm/s  # noqa: E731
        errs = []

        def each(t):
            ax.command(path(t))
            pos, _ = ax.actual()
            errs.append(abs(pos - path(max(0.0, t - 0.1))))

        await _cycles(ctx, 1.5, each=each)
        pos, t = ax.actual()
        assert pos == pytest.approx(10.0, abs=0.05)
        assert time.monotonic() - t < 0.05  # fresh TPDOs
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


async def test_drive_fault_and_emcy_fault_the_axis_until_reset(room):
    ctx, ax = await _axis(room)
    try:
        await _cycles(ctx, 0.05)
        await ax.activate()
        room.drives[3].inject_fault(cia402.EMCY_OVERCURRENT)
        await _cycles(ctx, 0.1)
        assert ax.state.value == "fault"
        ok, why = ax.healthy
        assert not ok and "0x2310" in why
        with pytest.raises(DeviceError):
            ax.command(1.0)
        await ax.reset_fault()
        assert ax.state.value == "inactive"  # acknowledged: not moving, not enabled
        await ax.activate()
        assert ax.healthy[0]
    finally:
        await ax.close()


async def test_a_hung_cycle_stops_the_heartbeat_and_the_drive_stops_itself(room):
    ctx, ax = await _axis(room)
    sim = room.drives[3]
    try:
        await _cycles(ctx, 0.1)
        await ax.activate()
        await _cycles(ctx, 0.1, each=lambda t: ax.command(min(1.0, 10 * t)))
        t_hang = time.monotonic()
        await asyncio.sleep(0.3)  # no end_cycle: no master heartbeat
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
        await ax.activate()
        sim.tpdo_muted = True
        await _cycles(ctx, 0.15)
        ok, why = ax.healthy
        assert not ok and "TPDO" in why
        assert ax.state.value == "fault" and "TPDO" in ax.fault_reason  # latched by the driver's own watch
        sim.tpdo_muted = False
        await _cycles(ctx, 0.05)
        await ax.reset_fault()
        await ax.activate()
        assert ax.healthy[0]
        sim.mute_heartbeat()
        await _cycles(ctx, 0.2)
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
        bus = {"interface": "slcan", "channel": info["slcan"], "options": {"sleep_after_open": 0}}
        d["motion"]["axes"] = [
            {"joint": j, "drive": {"backend": "cia402", "bus": bus, "node_id": 2 + i, "counts_per_unit": K}}
            for i, j in enumerate(["J1", "J2", "J3", "J4", "J5"])
        ]
        cfg = parse_config(d)
        ctx = DeviceContext()
        ax = _build(Cia402Axis, cfg, cfg.motion.axes[1], ctx)
        await ax.connect()
        try:
            await _cycles(ctx, 0.1)
            await ax.activate()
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
