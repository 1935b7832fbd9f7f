"""What is published is what was written (issue 14): a fault that latches between the safety
verdict and the power write (an axis command that raises, a focus link error whose handler runs
while the write is in flight, a driver's off request) forces that cycle's write off, and the
cycle outcome, ``status``, the session recording, the treatment record's audit and the plan's
dwell and energy all say off: a spot's dwell counts only what was delivered."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest

from drivers.base import Device
from drivers.errors import DeviceError, DeviceProtocolError
from niuts_daemon.cycle import CycleOutcome
from niuts_daemon.operations import Operations
from niuts_daemon.records.session import SessionRecorder, read_session
from niuts_daemon.records.treatment import TreatmentRecord
from tests.unit.niuts_daemon.cycle_rig import Rig, RigService


class Audit:
    """The cycle's ``on_power``: every power write it made, in order."""

    def __init__(self) -> None:
        self.writes: list[tuple[float, bool, tuple[str, ...]]] = []

    def __call__(self, level: float, enable: bool, reasons: tuple[str, ...]) -> None:
        self.writes.append((level, enable, tuple(reasons)))

    @property
    def last_on(self) -> bool:
        level, enable, _ = self.writes[-1]
        return enable and level > 0


def service_fault_handler(rig: Rig) -> Callable[[Device, str], None]:
    """What Service._device_fault does: latch, the trip line now, the verified off as a task."""

    def handler(dev: Device, reason: str) -> None:
        rig.supervisor.fault("focus_fault" if dev is rig.focus else "drive_fault", f"{dev.name}: {reason}")
        assert rig.watchdog is not None
        rig.watchdog.off_now(f"{dev.name}: {reason}")
        asyncio.get_running_loop().create_task(rig.power.safe_off())

    return handler


async def _following(rig: Rig) -> CycleOutcome:
    """Power on while the servo follows (so that each cycle commands the axes)."""
    rig.controls.following = True
    out = await rig.powered()
    assert rig.axes[0].commands, "the servo commands the axes while following"
    return out


def _assert_published_off(rig: Rig, out: CycleOutcome, audit: Audit) -> None:
    assert rig.power.writes[-1] == (0.0, False) and not rig.power.powered
    assert not out.verdict.enable and out.verdict.level == 0.0 and out.verdict.reasons
    assert rig.cycle.latest is out
    assert not audit.last_on, audit.writes[-3:]


@pytest.mark.parametrize(
    "error",
    [DeviceError("axis:X", "serial write failed"), OSError(5, "Input/output error")],
    ids=["device_error", "os_error"],
)
async def test_an_axis_command_that_raises_mid_cycle_forces_the_write_off(error: Exception):
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        await _following(rig)
        assert audit.last_on

        def raising(setpoint: float) -> None:
            raise error

        rig.axes[0].command = raising  # type: ignore[method-assign]
        out = await rig.step()
        assert "drive_fault" in rig.supervisor.faults and "axis:X" in rig.supervisor.faults["drive_fault"]
        _assert_published_off(rig, out, audit)


async def test_a_focus_link_error_whose_handler_runs_between_verdict_and_write_forces_it_off():
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        rig.focus.set_fault_handler(service_fault_handler(rig))  # type: ignore[arg-type]
        await _following(rig)
        original = rig.axes[0].command

        def command_then_focus_fails(setpoint: float) -> None:
            original(setpoint)
            rig.focus.fault("serial read error: device reports readiness to read but returned no data")

        rig.axes[0].command = command_then_focus_fails  # type: ignore[method-assign]
        out = await rig.step()
        assert "focus_fault" in rig.supervisor.faults
        _assert_published_off(rig, out, audit)


async def test_a_focus_link_error_while_the_write_is_in_flight_turns_the_written_power_off():
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        rig.focus.set_fault_handler(service_fault_handler(rig))  # type: ignore[arg-type]
        await rig.powered()
        write: Callable[[float, bool], Awaitable[None]] = rig.power.set_output

        async def write_while_the_focus_fails(level: float, enable: bool) -> None:
            if enable:  # the port's reader callback runs while this write awaits the module
                rig.focus.fault("port closed (USB-UART unplugged)")
                await asyncio.sleep(0.01)  # the handler's safe off runs first; then the write lands
            await write(level, enable)

        rig.power.set_output = write_while_the_focus_fails  # type: ignore[method-assign]
        out = await rig.step()
        assert "focus_fault" in rig.supervisor.faults
        _assert_published_off(rig, out, audit)


async def test_a_drivers_off_request_on_its_way_is_published_as_the_off_it_wrote():
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        await rig.powered()
        assert rig.watchdog is not None
        rig.watchdog.request_off("axis:Y: EMCY 0x7500")  # a listener thread; the loop has not latched it yet
        out = await rig.step()
        assert not rig.supervisor.faults  # the latch is still on its way ...
        assert out.verdict.reasons == ("fast_off_pending",)  # ... and the outcome says what was written
        _assert_published_off(rig, out, audit)


async def test_status_recording_and_treatment_record_say_off_after_a_mid_cycle_fault(tmp_path):
    async with Rig() as rig:
        svc = RigService(rig)
        ops = Operations(rig.cfg, rig.supervisor, rig.controls, svc)
        record = TreatmentRecord(tmp_path / "records")
        rig.cycle.on_power = lambda level, enable, reasons: record.power(level, enable, reasons)
        rec = SessionRecorder(tmp_path / "s.h5", rig.cfg)

        def published(out: CycleOutcome) -> None:
            ops.on_outcome(out)
            rec.add(out, rig.supervisor.mode.value, rig.power.output)

        rig.cycle.on_outcome = published
        try:
            await _recorded_fault(rig, ops, record, rec, tmp_path)
        finally:
            rec.close()


async def _recorded_fault(
    rig: Rig, ops: Operations, record: TreatmentRecord, rec: SessionRecorder, tmp_path: Any
) -> None:
    await _following(rig)
    assert record.enable and record.level > 0

    def raising(setpoint: float) -> None:
        raise DeviceError("axis:X", "serial write failed")

    rig.axes[0].command = raising  # type: ignore[method-assign]
    out = await rig.step()
    st = ops.status()
    assert st["verdict"] == list(out.verdict.reasons) and st["verdict"]
    assert st["power"]["state"] == "off", st["power"]
    assert not record.enable, "the treatment record saw the off the cycle wrote"
    irradiated = record.irradiation_s
    await asyncio.sleep(0.05)
    record.power(0.0, False)
    assert record.irradiation_s == pytest.approx(irradiated), "no irradiation counted after the off"
    rec.close()
    s = read_session(tmp_path / "s.h5")
    assert s["verdicts"][-1] == ",".join(out.verdict.reasons) and s["verdicts"][-1]
    assert s["cycles"]["power_enable"][-1] == 0.0


async def test_a_plans_dwell_and_energy_count_only_what_was_written():
    async with Rig() as rig:
        svc = RigService(rig)
        ops = Operations(rig.cfg, rig.supervisor, rig.controls, svc)
        rig.cycle.on_outcome = ops.on_outcome
        ops.load_plan("p", [{"offset_mm": [0.0, 0.0, 0.0], "level": 0.5, "dwell_s": 60.0}])
        await ops.arm("op")
        await ops.fire("op")
        ops.track(True)
        await rig.step(rig.cfg.target.settle_cycles + 1)
        assert rig.power.powered
        assert rig.watchdog is not None
        plan: Any = ops.plan
        before = (plan.dwell_done_s, plan.energy_level_s)
        rig.watchdog.request_off("axis:Y: EMCY 0x7500")  # every later write is off until the loop latches it
        for _ in range(3):
            out = await rig.step()
            assert not out.verdict.enable
        assert rig.supervisor.irradiating, "the fault is still on its way: only the write was off"
        assert (plan.dwell_done_s, plan.energy_level_s) == before, "dwell counted while power was off"


async def test_an_end_of_cycle_hook_that_fails_after_the_write_is_published_as_off():
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        await rig.powered()

        def sync() -> None:  # the CAN master's SYNC, after the power write
            raise OSError(105, "No buffer space available")

        rig.cycle.cycle_hooks = [sync]
        out = await rig.step()
        assert "drive_fault" in rig.supervisor.faults
        assert out.verdict.reasons == ("drive_fault",)
        _assert_published_off(rig, out, audit)


async def test_a_deadline_missed_after_the_write_is_published_as_off():
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        await rig.powered()
        rig.cycle.budget = 0.05
        rig.cycle.cycle_hooks = [lambda: time.sleep(0.08)]  # the write went out in time; the cycle did not end in time
        out = await rig.step()
        assert not out.deadline_met and "deadline_miss" in rig.supervisor.faults
        assert not rig.power.powered and not out.verdict.enable
        assert "deadline_miss" in out.verdict.reasons, out.verdict
        assert not audit.last_on


async def test_a_sources_device_error_latches_and_the_cycle_goes_on():
    async with Rig() as rig:
        await rig.powered()
        err = DeviceProtocolError("frames:center", "IMAGE from 'Image': 64x48 px, but plane 'center' is 400x300 px")
        rig.sources[0].push_error(err)
        rig.sources[1].push(rig.image)
        assert await rig.cycle.once() is None  # no outcome from this cycle, and no exception out of it
        assert rig.supervisor.faults["frame_source_error"] == str(err)
        assert not rig.power.powered
        out = await rig.step()  # the next cycle runs, power off while the fault is latched
        assert not out.verdict.enable and "fault_latched" in out.verdict.reasons


async def test_a_power_write_that_raises_anything_latches_and_leaves_the_output_off():
    async with Rig() as rig:
        audit = Audit()
        rig.cycle.on_power = audit
        await rig.powered()

        async def broken(level: float, enable: bool) -> None:  # a driver's bug: an empty reply indexed
            raise IndexError("list index out of range")

        rig.power.set_output = broken  # type: ignore[method-assign]
        out = await rig.step()  # no exception out of the cycle
        assert rig.supervisor.faults["power_output"] == "power:fake: IndexError('list index out of range')"
        _assert_published_off(rig, out, audit)
