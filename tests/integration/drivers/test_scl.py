"""The real SCL (RS-232) axis driver against its simulated drive on a pseudo-terminal, with
each fault knob: silence, garbage, truncated replies, slow replies, a drive alarm."""

from __future__ import annotations

import asyncio
import tomllib

import pytest

from drivers.errors import DeviceProtocolError, DeviceTimeout
from drivers.motion.scl import _INT, REPLY_HEX4, REPLY_INT, SclAxis, SclError, SerialLine, reply_timeout_s
from drivers.registry import DeviceContext
from niuts_daemon.config import parse_config
from niuts_daemon.devices import axis_spec
from niuts_daemon.errors import DeviceError
from niuts_daemon.robot import five_dof
from simroom.devices.scl_drive import SimSclDrive
from tests.paths import DEFAULT_CONFIG


def _build(cls, cfg, axis, ctx):
    """The axis backend ``cls`` for ``axis``, built as the service builds it: its own model and a spec."""
    return cls(axis.drive, axis_spec(cfg, axis), ctx)


@pytest.fixture
def drive():
    d = SimSclDrive(position_steps=0, max_rps=3.4).start()
    yield d
    d.close()


def _axis(path: str) -> SclAxis:
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["robot"] = five_dof.robot().model_dump()
    d["motion"]["axes"] = [
        {
            "joint": "J1",
            "max_status_age_ms": 100.0,
            "drive": {"backend": "scl", "port": path},
        }
    ] + [{"joint": j, "drive": {"backend": "sim"}} for j in ("J2", "J3", "J4", "J5")]
    cfg = parse_config(d)
    return _build(SclAxis, cfg, cfg.motion.axes[0], DeviceContext())


async def test_connect_configures_enables_moves_and_reports_position(drive):
    ax = _axis(drive.path)
    await ax.connect()
    try:
        assert ax.state.value == "inactive" and ax.actual()[0] == 0.0
        assert "EG36000" in drive.commands and any(c.startswith("VE") for c in drive.commands)
        await ax.activate()
        assert drive.enabled
        ax.command(30.0)  # degrees
        await asyncio.sleep(0.6)
        pos, t = ax.actual()
        assert pos == pytest.approx(30.0, abs=0.01)
        assert drive.position == 3000
        assert ax.healthy == (True, "")
        await ax.deactivate()
        assert not drive.enabled
    finally:
        await ax.close()


@pytest.mark.parametrize(
    "mode, reason",
    [
        ("silent", "no reply to"),
        ("garbage", "not ASCII|is not"),
        ("truncated", "without CR"),
        ("wrong_form", "is not"),
        ("slow", "no reply to"),
    ],
)
async def test_each_fault_knob_faults_the_axis_with_the_reason(drive, mode, reason):
    ax = _axis(drive.path)
    await ax.connect()
    try:
        await ax.activate()
        drive.mode = mode
        await asyncio.sleep(0.5)
        assert ax.state.value == "fault"
        assert any(r in ax.fault_reason for r in reason.split("|")), ax.fault_reason
        with pytest.raises(DeviceError):
            ax.command(1.0)
        assert not ax.healthy[0]
    finally:
        drive.mode = "ok"
        await ax.close()


async def test_a_late_reply_the_policy_tolerates_puts_the_axis_in_doubt_and_the_line_back_in_step(drive):
    """The daemon's late tolerance (``service.late_tolerance``) takes a late reply for a late
    event, not a fault: the axis is in doubt (power off) while the line waits for that reply
    and drops it, so the next command's reply is its own; then it polls and moves as before."""
    ax = _axis(drive.path)
    asked: list[tuple[str, str]] = []
    doubts: list[str] = []

    def policy(kind: str, detail: str) -> bool:
        asked.append((kind, detail))
        return True

    ax.set_late_policy(policy)
    await ax.connect()
    try:
        await ax.activate()
        drive.slow_s, drive.late_next = 0.04, 1  # past every poll timeout (<= 21.8 ms), within the 100 ms age
        for _ in range(60):
            doubts.append(ax.in_doubt)
            await asyncio.sleep(0.005)
        assert len(asked) == 1 and asked[0][0] == "drive_reply_late" and "no reply to" in asked[0][1], asked
        assert any("no reply to" in d for d in doubts) and ax.in_doubt == "", doubts
        assert ax.state.value == "active" and ax.healthy == (True, "")
        ax.command(10.0)  # degrees; the replies are in step: DI/FP acknowledged, IE read
        await asyncio.sleep(0.5)
        assert ax.actual()[0] == pytest.approx(10.0, abs=0.01) and ax.state.value == "active"
    finally:
        await ax.close()


async def test_a_request_while_a_late_reply_is_pending_waits_for_it_and_gets_its_own(drive):
    """Acknowledgements all look alike (``%``), so no request may take a late reply for its
    own: the next request (the poll's, or an enable or disable waiting for the line) first
    waits for the late one and drops it."""
    line = SerialLine("scl", drive.path, 9600, None)
    try:
        drive.slow_s, drive.late_next = 0.04, 1
        with pytest.raises(DeviceTimeout, match="no reply to 'IE'"):
            await line.request("IE", REPLY_INT)
        reply = await line.request("SC", REPLY_HEX4, floor_s=0.1)
        assert reply.startswith("SC="), reply  # not the late "IE=0"
    finally:
        line.close()


async def test_a_late_reply_that_does_not_fit_its_command_is_a_line_out_of_step():
    """The late reply is checked against the command that timed out: a query's ``XX=``, an
    acknowledgement's ``%``/``*``/``?N``. Anything else says the line is out of step."""
    import os

    master, slave = os.openpty()
    line = SerialLine("scl", os.ttyname(slave), 9600, 0.01)
    try:
        with pytest.raises(DeviceTimeout):
            await line.request("IE", REPLY_INT)  # nobody answers within 10 ms
        os.write(master, b"%\r")  # an acknowledgement, where IE's reply must be IE=...
        with pytest.raises(DeviceProtocolError, match="does not fit 'IE'"):
            await line.resync(0.5)
        assert await line.resync(0.0)  # nothing pending any more
    finally:
        line.close()
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("tolerate, mode", [(False, "ok"), (True, "silent")])
async def test_a_late_reply_faults_when_the_policy_says_so_or_when_it_never_comes(drive, tolerate, mode):
    """A policy that says this one latches (a pattern of lateness): the axis faults as without
    one. A tolerated reply that never comes within the position's age limit: silence, a fault."""
    ax = _axis(drive.path)
    ax.set_late_policy(lambda kind, detail: tolerate)
    await ax.connect()
    try:
        await ax.activate()
        drive.slow_s, drive.late_next = 0.04, 1
        drive.mode = mode
        await asyncio.sleep(0.4)
        assert ax.state.value == "fault" and "no reply to" in ax.fault_reason, ax.fault_reason
        if tolerate:
            assert "nor later" in ax.fault_reason, ax.fault_reason
    finally:
        drive.mode = "ok"
        await ax.close()


@pytest.mark.parametrize("mode", ["garbage", "wrong_form"])
async def test_a_reply_of_the_wrong_form_is_a_named_error_that_faults_the_axis_at_once(drive, mode):
    # the fault handler is what turns power off in the service (the trip line, then the verified write)
    ax = _axis(drive.path)
    faults: list[tuple[str, str]] = []
    ax.set_fault_handler(lambda dev, why: faults.append((dev.name, why)))
    await ax.connect()
    try:
        await ax.activate()
        with pytest.raises(SclError, match="is not|not ASCII"):  # the error the poll task faults the axis with
            drive.mode = mode
            await ax._query("IE", _INT)
        await asyncio.sleep(0.1)
        assert ax.state.value == "fault" and len(faults) == 1
        assert faults[0][0] == ax.name and ("is not" in faults[0][1] or "not ASCII" in faults[0][1]), faults
        assert ax._poll.done() and ax._poll.exception() is None  # ended by the fault, not by an escaped error
    finally:
        drive.mode = "ok"
        await ax.close()


async def test_an_unexpected_error_in_the_poll_faults_the_axis_rather_than_ending_it_silently(drive, monkeypatch):
    ax = _axis(drive.path)
    await ax.connect()
    try:
        await ax.activate()

        async def broken(floor_s: float = 0.0) -> None:
            raise ValueError("not a DeviceError")

        monkeypatch.setattr(ax, "_read_state", broken)
        await asyncio.sleep(0.1)
        assert ax.state.value == "fault" and "poll task failed: ValueError('not a DeviceError')" in ax.fault_reason
    finally:
        await ax.close()


async def test_the_port_gone_faults_the_axis_and_drops_its_reader(drive):
    ax = _axis(drive.path)
    await ax.connect()
    try:
        await ax.activate()
        line = ax.line
        drive.close()  # the USB-serial adapter unplugged: the port reports an error on every read
        await asyncio.sleep(0.15)
        assert ax.state.value == "fault", ax.state
        assert "serial read failed" in str(line.read_error)  # the reader saw it, and went
        assert "serial read failed" in ax.fault_reason or "serial write of" in ax.fault_reason, ax.fault_reason
        loop = asyncio.get_running_loop()
        assert not loop.remove_reader(line.ser.fileno())  # already removed (or never re-added): no busy loop
    finally:
        await ax.close()


def test_reply_timeouts_follow_the_baud_rate_and_the_reply_length():
    # 18 characters of 10 bits at 9600 baud and 3 ms of turnaround; at 115200 the line is 12 times faster
    assert reply_timeout_s(9600, "IE", REPLY_INT) == pytest.approx(18 * 10 / 9600 + 0.003)
    assert reply_timeout_s(9600, "SC", REPLY_HEX4) == pytest.approx(11 * 10 / 9600 + 0.003)
    assert reply_timeout_s(115200, "IE", REPLY_INT) * 1e3 == pytest.approx(4.56, abs=0.01)
    # silence is seen within the poll gap and the longest poll reply's timeout: 26.8 ms at 9600 baud
    assert 5.0 + reply_timeout_s(9600, "IE", REPLY_INT) * 1e3 < 30.0


async def test_a_drive_alarm_faults_the_axis_and_reset_brings_it_back_disabled(drive):
    ax = _axis(drive.path)
    await ax.connect()
    try:
        await ax.activate()
        drive.alarm(0x0002)
        await asyncio.sleep(0.2)
        assert ax.state.value == "fault" and "alarm code 0x0002" in ax.fault_reason
        await ax.reset_fault()
        assert ax.state.value == "inactive" and not drive.enabled
        await ax.activate()
        assert ax.healthy[0]
    finally:
        await ax.close()


async def test_no_drive_on_the_port_is_a_clear_error(drive):
    drive.mode = "silent"
    ax = _axis(drive.path)
    with pytest.raises(DeviceError, match="no reply to 'RV'"):
        await ax.connect()
    await ax.close()
    with pytest.raises(DeviceError, match="cannot open serial port"):
        await _axis("/dev/does-not-exist").connect()


async def test_refused_commands_are_reported_with_the_drive_code(drive):
    drive.max_rps = 0.01  # the drive refuses the configured speed as out of range
    ax = _axis(drive.path)
    with pytest.raises(DeviceError, match=r"refused 'VE.*\(\?5\)"):
        await ax.connect()
    await ax.close()
