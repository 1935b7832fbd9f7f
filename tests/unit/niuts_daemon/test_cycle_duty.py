"""Issue 18's options wired into the staged cycle (over the in-memory fakes): the late-cycle
tolerance, the predicted-error power law and the servo feed-forward. Each is off by default."""

from __future__ import annotations

import asyncio
import time
import tomllib
from typing import Any

import numpy as np

from niuts_daemon.config import Config, parse_config
from niuts_daemon.power_law import PredictedErrorLaw
from tests.paths import DEFAULT_CONFIG
from tests.unit.niuts_daemon.cycle_rig import Rig, operations_on


def config(**sections: dict[str, Any]) -> Config:
    """The rig's configuration (5 frames/s, 100 ms budget) with these sections' keys replaced."""
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["service"].update({"frame_rate_hz": 5.0, "cycle_budget_ms": 100.0, "watchdog_ms": 1000.0})
    for name, values in sections.items():
        d[name].update(values)
    return parse_config(d)


async def test_every_option_is_off_by_default():
    async with Rig() as rig:
        assert rig.cycle.power_law is None and rig.cycle.lateness.tolerance == 0
        assert rig.cfg.servo.feed_forward is False


async def test_a_deadline_miss_within_the_late_tolerance_only_withholds_power():
    async with Rig(config(service={"late_tolerance": 1, "late_window_s": 60.0}), budget_s=None) as rig:
        rig.cycle.budget = 1.0
        await rig.powered()
        rig.cycle.budget = 0.02
        rig.axes[0].read_delay_s = 0.03  # the locate stage blows the budget
        out = await rig.step()
        assert not out.deadline_met and rig.power.output == (0.0, False)
        assert not rig.supervisor.faults and rig.cycle.lateness.withheld == 1  # withheld, not latched
        rig.axes[0].read_delay_s = 0.0
        rig.cycle.budget = 1.0
        out = await rig.step()  # on time, but the last cycle was late: still off
        assert out.deadline_met and "deadline_missed" in out.verdict.reasons
        out = await rig.step()
        assert out.verdict.enable and rig.power.powered, out.verdict.reasons  # back on, never re-armed
        rig.cycle.budget = 0.02
        rig.axes[0].read_delay_s = 0.03
        await rig.step()  # the second within the window latches
        assert "deadline_miss" in rig.supervisor.faults and not rig.power.powered


async def test_a_stale_frame_wait_within_the_late_tolerance_only_withholds_power():
    async with Rig(config(service={"late_tolerance": 1})) as rig:
        await rig.powered()
        assert await rig.cycle.once() is None  # nobody pushes a frame
        assert not rig.supervisor.faults and not rig.power.powered and rig.cycle.lateness.withheld == 1
        out = await rig.step()  # a frame again, but the cycle before was late: still off
        assert not out.verdict.enable and not rig.supervisor.faults
        assert await rig.cycle.once() is None  # the second within the window latches
        assert "stale_frames" in rig.supervisor.faults


async def test_the_predicted_law_waits_a_breath_after_a_start_by_default():
    async with Rig(config(target={"power_law": "predicted"})) as rig:
        law = rig.cycle.power_law
        assert isinstance(law, PredictedErrorLaw)
        assert law.min_span_s == rig.cfg.target.uncertainty_span_s == 5.0
    async with Rig(config(target={"power_law": "predicted", "uncertainty_span_s": 2.5})) as rig:
        assert rig.cycle.power_law.min_span_s == 2.5


async def test_an_acknowledged_fault_keeps_the_loops_moves_from_before_the_first_cycle_that_saw_it():
    async with Rig(config(target={"power_law": "predicted", "uncertainty_span_s": 0.0})) as rig:
        law = rig.cycle.power_law
        assert isinstance(law, PredictedErrorLaw)
        rig.consent()
        for _ in range(30):  # frames a period apart, as the scanner sends them
            await rig.step()
            await asyncio.sleep(rig.cycle.period)
        before = list(law._move_t)
        assert before, "the cycle measures the error's moves"
        rig.supervisor.fault("drive_fault", "test")
        await rig.step(5)  # cycles that see the fault latched
        t_seen = rig.cycle._fault_seen_t
        assert t_seen is not None and t_seen > before[-1]
        await operations_on(rig).acknowledge("test")
        kept = list(law._move_t)
        assert len(kept) >= 10 and kept == [t for t in before if t < t_seen - 2 * rig.cycle.period]
        assert rig.cycle._fault_seen_t is None
        rig.cycle.restart_servo()  # following starts: none kept
        assert not law._move_t


async def test_the_predicted_power_law_decides_the_level_and_screens_with_its_own_limit():
    # the span of moves the law waits for after a (re)start (a breath) is the law's own test's
    async with Rig(config(target={"power_law": "predicted", "uncertainty_span_s": 0.0})) as rig:
        law = rig.cycle.power_law
        assert isinstance(law, PredictedErrorLaw)
        assert law.min_span_s == 0.0
        rig.consent()
        out = await rig.step(5)
        assert out.verdict.level == 0.0, "no power before the law has its samples"
        # the verdict says it is the law, not the plan, that gives no power
        assert "error_bound_unknown" in out.verdict.reasons and "no_power_requested" not in out.verdict.reasons
        for _ in range(law.min_samples + 10):
            out = await rig.step()
            if out.verdict.enable:
                break
        assert out.verdict.enable and 0.0 < out.verdict.level <= rig.cfg.hifu.planned_level, out.verdict.reasons
        assert law._ages and law._intervals, "the cycle times its writes from the frames' capture"
        assert all(0.0 <= a < 1.0 for a in law._ages)
        assert rig.cycle._screen(0, rig.cycle.tracking.tracks[0]) is None


async def test_feed_forward_follows_with_a_command_every_cycle():
    async with Rig(config(servo={"feed_forward": True, "lead_s": 0.0})) as rig:
        rig.controls.tracking = True
        rig.controls.following = True
        for _ in range(6):
            out = await rig.step()
            assert out.command.setpoint is not None and np.all(np.isfinite(out.command.setpoint))
        assert not rig.supervisor.faults


async def test_a_drives_late_reply_within_the_late_tolerance_turns_this_write_off_and_holds_power_off_while_in_doubt():
    """The SCL axis asks the cycle (its late policy) when a reply is late. Within the late
    tolerance: the write of the cycle it happened in is off (it came between the verdict and
    the write: the power write in flight), no fault latches, and power stays off while the axis is in
    doubt; then it comes back on, never re-armed. The next late event within the window latches."""
    async with Rig(config(service={"late_tolerance": 1, "late_window_s": 60.0})) as rig:
        await rig.powered()
        axis = rig.axes[0]
        power = rig.power
        real_set_output = power.set_output
        answers: list[bool] = []

        async def late_during_the_write(level: float, enable: bool) -> None:  # the poll's timeout fires meanwhile
            answers.append(rig.cycle.tolerate_late("drive_reply_late", "axis:X: no reply to 'IE' within 21.8 ms"))
            axis.doubt = "no reply to 'IE' within 21.8 ms"
            power.set_output = real_set_output
            await real_set_output(level, enable)

        power.set_output = late_during_the_write
        out = await rig.step()
        assert answers == [True] and not rig.supervisor.faults
        assert not out.verdict.enable and rig.power.output == (0.0, False), out.verdict
        out = await rig.step()  # still in doubt: off, by its own reason
        assert "drive_reply_late" in out.verdict.reasons and not rig.power.powered
        axis.doubt = ""  # the line is in step and a poll answered in time
        out = await rig.step()
        assert out.verdict.enable and rig.power.powered, out.verdict.reasons
        assert rig.cycle.tolerate_late("drive_reply_late", "again") is False  # the second within the window latches


async def test_a_late_reply_between_cycles_turns_power_off_at_once_without_a_trip_line():
    """Where the watchdog has no line of its own (a Modbus RTU output, the simulated one), the
    off cannot go through it: the late reply's off is the output's own verified safe off, at
    once, not the next cycle's write."""
    async with Rig(config(service={"late_tolerance": 1})) as rig:
        await rig.powered()
        rig.watchdog.off_now = lambda why: False  # no line of its own
        assert rig.cycle.tolerate_late("drive_reply_late", "axis:X: no reply to 'IE' within 21.8 ms")
        for _ in range(100):
            if not rig.power.powered:
                break
            await asyncio.sleep(0.001)
        assert rig.power.output == (0.0, False) and not rig.supervisor.faults
        out = await rig.step()  # the axis answers in time again (nothing keeps it in doubt): back on, never re-armed
        assert out.verdict.enable and rig.power.powered, out.verdict.reasons


async def test_the_master_heartbeat_goes_on_while_the_cycle_waits_for_the_power_write():
    """The verified write waits for the output module's answers: the cycle is alive, so its
    alive hooks (the CAN master's heartbeat) beat meanwhile, as while it waits for frames. A
    module slow by 30 ms had the drives' consumers stop the axes (EMCY 0x8130). A write that
    outlasts its timeout still faults."""
    async with Rig(config(hifu={"write_timeout_ms": 500.0})) as rig:
        await rig.powered()
        beats: list[float] = []
        rig.cycle.alive_hooks = [lambda: beats.append(time.monotonic())]
        writes: list[tuple[float, float]] = []
        real = rig.power.set_output

        async def slow_write(level: float, enable: bool) -> None:  # a module that answers 100 ms late
            t = time.monotonic()
            await asyncio.sleep(0.1)
            await real(level, enable)
            writes.append((t, time.monotonic()))

        rig.power.set_output = slow_write
        out = await rig.step()
        assert out.verdict.enable and not rig.supervisor.faults and len(writes) == 1
        t0, t1 = writes[0]
        assert len([t for t in beats if t0 < t < t1]) >= 2, (beats, writes)  # none without the beating wait
        rig.power.set_output = real
        rig.power.write_delay_s = 1.0  # past its timeout: a fault, as before
        await rig.step()
        assert "power_output" in rig.supervisor.faults
