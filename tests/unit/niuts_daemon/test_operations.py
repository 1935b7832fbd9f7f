"""The operator's commands (arm, fire, stop, acknowledge, follow, plans) over a real cycle on
in-memory fakes: the sequences, and every refusal named."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from drivers.base import DeviceState
from niuts_daemon.cycle import CycleOutcome
from niuts_daemon.operations import Refused
from niuts_daemon.stages import ServoState
from safety.interlocks import Verdict
from tests.unit.niuts_daemon.cycle_rig import Rig, operations_on


@pytest.fixture
async def ops():
    async with Rig() as rig:
        o = operations_on(rig)
        yield o


async def test_arm_fire_and_power_comes_on_only_through_the_cycle(ops):
    rig = ops.rig
    assert (await ops.arm("op"))["mode"] == "ARMED"
    assert (await ops.fire("op"))["mode"] == "IRRADIATING"
    assert not rig.power.powered, "arming and firing never turn power on by themselves"
    ops.track(True)
    await rig.step(rig.cfg.target.settle_cycles + 1)
    assert rig.power.output == (rig.cfg.hifu.planned_level, True)


async def test_arm_activates_an_inactive_output_and_refuses_a_faulted_one(ops):
    rig = ops.rig
    await rig.power.deactivate()
    await ops.arm("op")
    assert rig.power.state is DeviceState.ACTIVE
    ops.stop("op")
    rig.power.fault("read-back mismatch")
    with pytest.raises(Refused, match="the HIFU output is fault: acknowledge to reconnect it"):
        await ops.arm("op")
    assert rig.supervisor.mode.value == "DISARMED"


async def test_arm_is_refused_without_the_watchdogs_off_path(ops):
    rig = ops.rig
    rig.watchdog.stop()
    with pytest.raises(Refused, match="the cycle watchdog has no connection to the HIFU output"):
        await ops.arm("op")
    assert rig.supervisor.mode.value == "DISARMED"


async def test_arm_is_refused_first_when_the_calibration_chain_forbids_it(ops):
    ops.rig.calibration_refusals[:] = ["calibration file changed since start-up"]
    with pytest.raises(Refused, match="calibration: calibration file changed since start-up"):
        await ops.arm("op")
    assert ops.rig.supervisor.mode.value == "DISARMED"
    ops.rig.calibration_refusals.clear()
    assert (await ops.arm("op"))["mode"] == "ARMED"


async def test_arm_is_refused_while_a_fault_is_latched_and_ack_clears_it(ops):
    rig = ops.rig
    rig.supervisor.fault("stale_frames", "no frame within 67 ms")
    with pytest.raises(Refused, match=r"faults latched: \['stale_frames'\]; acknowledge first"):
        await ops.arm("op")
    before = rig.cycle.servo_state
    r = await ops.acknowledge("op")
    assert r == {"cleared": ["stale_frames"], "devices_not_recovered": []}
    assert rig.cycle.servo_state is not before and rig.cycle.servo_state == ServoState()
    assert rig.supervisor.mode.value == "DISARMED", "acknowledging never re-energises"
    assert (await ops.arm("op"))["mode"] == "ARMED"


async def test_fire_is_refused_unless_armed(ops):
    with pytest.raises(Refused, match="cannot fire from DISARMED: arm first"):
        await ops.fire("op")


async def test_stop_disarms_and_turns_power_off_now(ops):
    rig = ops.rig
    await ops.arm("op")
    await ops.fire("op")
    ops.track(True)
    await rig.step(rig.cfg.target.settle_cycles + 1)
    assert rig.power.powered
    offs = rig.power.safe_offs
    assert ops.stop("op") == {"mode": "DISARMED"}
    assert rig.controls.planned_level == 0.0
    await asyncio.sleep(0)  # the off is scheduled at once, ahead of the next cycle
    assert rig.power.safe_offs == offs + 1 and not rig.power.powered
    out = await rig.step()
    assert "not_irradiating" in out.verdict.reasons and not rig.power.powered


async def test_tracking_off_stops_irradiation(ops):
    rig = ops.rig
    await ops.arm("op")
    await ops.fire("op")
    assert ops.track(False) == {"tracking": False, "template": "first frame"}
    assert rig.supervisor.mode.value == "DISARMED"
    await asyncio.sleep(0)


async def test_follow_refuses_a_faulted_drive_and_ack_brings_it_back(ops):
    rig = ops.rig
    rig.axes[1].fault("following error")
    with pytest.raises(Refused, match="axis:Y is fault: acknowledge first"):
        await ops.follow(True)
    assert not rig.controls.following
    await ops.acknowledge("op")
    assert rig.axes[1].state is DeviceState.INACTIVE
    assert await ops.follow(True) == {"following": True}
    assert all(a.state is DeviceState.ACTIVE for a in rig.axes)


def _powered(out: CycleOutcome, t_end: float, on: bool = True) -> CycleOutcome:
    v = Verdict(0.5, True, ()) if on else Verdict(0.0, False, ("servo_error_over_limit",))
    return dataclasses.replace(out, t_end=t_end, verdict=v)


async def test_a_plan_counts_dwell_only_while_power_is_on_and_disarms_when_done(ops):
    rig = ops.rig
    spots = [
        {"offset_mm": [0.0, 0.0, 0.0], "level": 0.5, "dwell_s": 0.25},
        {"offset_mm": [1.0, 0.0, 0.0], "level": 0.4, "dwell_s": 0.25},
    ]
    ops.load_plan("stone-1", spots)
    assert rig.controls.planned_level == 0.0 and rig.controls.aim_offset_mm is None  # loaded, not fired
    await ops.arm("op")
    await ops.fire("op")
    assert rig.controls.planned_level == 0.5 and rig.controls.aim_offset_mm == (0.0, 0.0, 0.0)
    with pytest.raises(Refused, match="a plan cannot be loaded while IRRADIATING: stop first"):
        ops.load_plan("other", spots)
    out = await rig.step()
    t = out.t_end
    for k in range(1, 6):  # 0.5 s of cycles with power off: no dwell
        ops.on_outcome(_powered(out, t + 0.1 * k, on=False))
    assert ops.status()["plan"]["dwell_s"] == 0.0
    t += 0.5
    for k in range(1, 4):  # 0.3 s with power on: the first spot is done
        ops.on_outcome(_powered(out, t + 0.1 * k))
    st = ops.status()["plan"]
    assert st["done"] == 1 and st["spot"] == 1
    assert rig.controls.aim_offset_mm == (1.0, 0.0, 0.0) and rig.controls.planned_level == 0.4
    t += 0.3
    for k in range(1, 4):
        ops.on_outcome(_powered(out, t + 0.1 * k))
    assert rig.supervisor.mode.value == "DISARMED" and not ops.status()["plan"]["running"]
    assert [e for e, _ in ops.svc.audited] == ["plan_loaded", "spot_done", "spot_done", "plan_complete"]
    with pytest.raises(Refused, match="plan 'stone-1' is complete: load a plan"):
        await ops.fire("op")


async def test_the_template_is_refused_while_armed_and_for_the_wrong_number_of_rois(ops):
    async def progress(_: dict) -> None:
        pass

    with pytest.raises(Refused, match="1 ROIs for 2 planes"):
        await ops.template(1.0, [[0, 0, 32, 32]], progress)
    await ops.arm("op")
    with pytest.raises(Refused, match="stop irradiation before recording the pre-operative clip"):
        await ops.template(1.0, None, progress)


async def test_status_reports_mode_planes_power_and_devices(ops):
    rig = ops.rig
    ops.track(True)
    await rig.step(2)
    st = ops.status()
    assert st["mode"] == "DISARMED" and st["tracking"] and st["watchdog_ready"]
    assert [p["name"] for p in st["planes"]] == ["center", "lateral"]
    assert all(p["state"] == "tracking" for p in st["planes"])
    assert st["power"]["state"] == "off" and (st["power"]["level"], st["power"]["enable"]) == (0.0, False)
    assert st["counters"]["cycles"] == 2 and st["cycle_ms"]["budget"] == rig.cfg.service.cycle_budget_ms
    assert {d["name"] for d in st["devices"]} >= {"power:fake", "axis:X"}
    assert st["verdict"] == ["not_irradiating", "no_power_requested"]
