"""The cycle over in-memory fakes: power only when every check holds, faults turn it off and
latch, every stage is timed. No room process: each cycle is a frame pair the test pushes."""

from __future__ import annotations

import asyncio
import time

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from niuts_daemon.cycle import STAGES, EarlyTracks
from niuts_daemon.errors import FrameError
from niuts_daemon.tracking import plain
from tests.unit.niuts_daemon.cycle_rig import Rig, config, speckle


async def test_power_is_on_when_every_check_holds_and_off_while_disarmed():
    async with Rig() as rig:
        rig.controls.tracking = True
        rig.controls.planned_level = 0.5
        out = await rig.step(5)
        tc = rig.cfg.target
        assert all(p.trusted for p in out.planes) and out.estimate.error_norm < tc.limit_mm - tc.estimate_margin_mm
        assert not out.verdict.enable and out.verdict.reasons == ("not_irradiating",)
        assert not any(w[1] or w[0] > 0 for w in rig.power.writes), "power while disarmed"
        out = await rig.powered()
        assert out.verdict.level == 0.5 and rig.power.output == (0.5, True)
        assert not rig.supervisor.faults


async def test_power_needs_the_error_known_and_within_the_limit_for_the_settle_cycles():
    async with Rig() as rig:
        await rig.step()  # not tracking: no error known in this cycle
        rig.consent()
        n = rig.cfg.target.settle_cycles
        levels = [(await rig.step()).verdict.level for _ in range(n + 1)]
        assert levels == [0.0] * (n - 1) + [0.5, 0.5]  # the first tracked cycle, and n - 1 before it


async def test_no_frame_within_the_stale_limit_latches_and_turns_power_off():
    async with Rig() as rig:
        await rig.powered()
        trips_before = len(rig.line.trips)
        # the limit runs from the last frames' arrival (the last cycle's start), not from this wait
        last = rig.cycle.latest.t_start if rig.cycle.latest is not None else time.monotonic()
        assert await rig.cycle.once() is None  # nobody pushes a frame
        waited = time.monotonic() - last
        assert waited >= rig.cycle.stale_after - 0.002  # (asyncio may wake a timer its clock's resolution early)
        assert "stale_frames" in rig.supervisor.faults and not rig.power.powered
        assert rig.power.safe_offs >= 1 and len(rig.line.trips) > trips_before  # off through the trip line first
        out = await rig.step()
        assert not out.verdict.enable and "fault_latched" in out.verdict.reasons


async def test_a_frame_older_than_the_stale_limit_on_arrival_is_a_fault():
    async with Rig() as rig:
        await rig.powered()
        out = await rig.step(age_s=rig.cycle.stale_after + 0.05)
        assert "stale_frames" in rig.supervisor.faults
        assert "frames_stale" in out.verdict.reasons and rig.power.output == (0.0, False)


async def test_a_corrupt_frame_latches_its_kind():
    async with Rig() as rig:
        await rig.powered()
        rig.sources[0].push_error(FrameError("center", "all black", seq=7, kind="black_frame"))
        rig.sources[1].push(rig.image)
        assert await rig.cycle.once() is None
        assert rig.supervisor.faults["black_frame"] == "center frame 7: all black"
        assert not rig.power.powered


async def test_a_deadline_miss_latches_and_power_goes_off_in_that_cycle():
    async with Rig(config(cycle_budget_ms=20.0), budget_s=None) as rig:
        assert rig.cycle.budget == 0.02
        rig.cycle.budget = 1.0  # power on without a miss from this machine's load
        await rig.powered()
        rig.cycle.budget = 0.02
        rig.axes[0].read_delay_s = 0.03  # the locate stage reads the drives: now it blows the budget
        out = await rig.step()
        assert not out.deadline_met and out.cycle_ms > 20.0
        assert rig.cycle.counters.deadline_misses == 1 and "deadline_miss" in rig.supervisor.faults
        assert "deadline_missed" in out.verdict.reasons and rig.power.output == (0.0, False)
        assert any(r == "deadline_missed" for _, r in rig.line.trips), "off through the trip line as it overran"
        rig.axes[0].read_delay_s = 0.0
        rig.cycle.budget = 1.0
        out = await rig.step()
        assert out.deadline_met and "fault_latched" in out.verdict.reasons  # latched until acknowledged


async def test_a_drive_fault_mid_treatment_forces_the_write_off():
    async with Rig() as rig:
        await rig.powered()
        rig.axes[1].fault("EMCY 0x2310 overcurrent")
        out = await rig.step()
        assert not out.verdict.enable and "drive_not_ok" in out.verdict.reasons
        assert rig.supervisor.faults["drive_fault"] == "axis:Y: EMCY 0x2310 overcurrent"
        assert rig.power.writes[-1] == (0.0, False) and not rig.power.powered


async def test_a_failed_power_write_latches_and_falls_back_to_safe_off():
    async with Rig() as rig:
        await rig.powered()
        rig.power.fail_writes = "read-back mismatch"
        safe_offs = rig.power.safe_offs
        await rig.step()
        assert rig.supervisor.faults["power_output"] == "power:fake: read-back mismatch"
        assert rig.power.safe_offs > safe_offs and not rig.power.powered


async def test_a_hung_power_write_is_a_fault_after_the_write_timeout():
    async with Rig() as rig:
        await rig.powered()
        rig.power.write_delay_s = 1.0
        await rig.step()
        assert rig.supervisor.faults["power_output"] == "write timed out"
        assert not rig.power.powered


async def test_a_plane_losing_its_target_turns_power_off_before_the_cycle_runs():
    async with Rig() as rig:
        await rig.powered()
        other = speckle(rig.cfg, 99)  # nothing like the template: correlation drops
        trips = len(rig.line.trips)
        out = await rig.step(images=[other, rig.image])
        assert not out.planes[0].trusted or out.planes[0].score < rig.cfg.target.min_correlation
        assert not out.verdict.enable and rig.power.output == (0.0, False)
        early = [r for _, r in rig.line.trips[trips:]]
        assert early and early[0].startswith("center: "), early  # the early screen, named by its plane


async def test_every_stage_is_timed_and_a_slow_stage_shows_where_it_was():
    async with Rig() as rig:
        rig.controls.tracking = True
        out = await rig.step(3)
        assert set(out.stage_ms) == set(STAGES) and all(v >= 0 for v in out.stage_ms.values())
        timed = sum(out.stage_ms[s] for s in STAGES if s != "acquire")
        assert timed <= out.cycle_ms + 0.5  # the stages are parts of the cycle
        rig.axes[0].read_delay_s = 0.02
        out = await rig.step()
        assert out.stage_ms["locate"] >= 20.0 and out.stage_ms["servo"] < 20.0
        assert out.cycle_ms >= out.stage_ms["locate"]


async def test_each_stage_s_cpu_time_tells_work_from_waiting():
    async with Rig() as rig:
        rig.controls.tracking = True
        await rig.step(2)
        rig.axes[0].read_delay_s = 0.03  # the locate stage blocks (a slow device): wall time, no CPU
        out = await rig.step()
        assert set(out.stage_cpu_ms) == set(STAGES) - {"acquire"}
        assert out.stage_ms["locate"] >= 30.0 and out.stage_cpu_ms["locate"] < 10.0
        rig.axes[0].read_delay_s = 0.0
        track = rig.cycle.tracking.track

        def busy_track(*a, **k):  # the track stage computes: its CPU time is its wall time
            t_end = time.thread_time() + 0.03
            while time.thread_time() < t_end:
                pass
            return track(*a, **k)

        rig.cycle.tracking.track = busy_track
        out = await rig.step()
        assert out.stage_cpu_ms["track"] >= 2 * 30.0 * 0.9  # two planes, tracked early, credited
        assert out.stage_cpu_ms["track"] <= out.stage_ms["track"] + 1.0


async def test_the_cycle_beats_between_its_stages_not_only_while_it_waits():
    """The alive hooks (the CAN master's heartbeat) run after the tracking and after the servo,
    so that a cycle busy within its budget does not fall silent for the drives' heartbeat
    consumers; a cycle that hangs in a stage still sends nothing (no hook runs inside one)."""
    async with Rig() as rig:
        beats: list[float] = []
        rig.cycle.alive_hooks = [lambda: beats.append(time.monotonic())]
        rig.controls.tracking = True
        await rig.step(2)
        rig.axes[0].read_delay_s = 0.05  # the locate stage hangs for 50 ms
        beats.clear()
        out = await rig.step()
        inside = [t for t in beats if out.t_start <= t <= out.t_end]
        assert inside, "no beat within the cycle"
        # one beat after the (early) tracking, before the hung locate; the next only after it
        gaps = sorted(t2 - t1 for t1, t2 in zip(sorted(beats), sorted(beats)[1:], strict=False))
        assert gaps and gaps[-1] >= 0.045, "a beat came from inside the hung stage"


async def test_without_the_watchdog_power_stays_off():
    async with Rig(watchdog=False) as rig:
        rig.consent()
        out = await rig.step(5)
        assert "watchdog_not_ready" in out.verdict.reasons and not rig.power.powered


async def test_a_frame_wait_that_outlived_its_cycle_tracks_nothing():
    """The early-tracking guard: a wait begun for one cycle's EarlyTracks must not track into
    another's when its frame comes late."""
    async with Rig() as rig:
        rig.controls.tracking = True
        await rig.step(2)
        mine = rig.cycle._early = EarlyTracks(2)
        wait = asyncio.create_task(rig.cycle._take(0))
        await asyncio.sleep(0)
        rig.cycle._early = EarlyTracks(2)  # the cycle moved on while plane 0's frame was in transit
        f = rig.sources[0].push(rig.image)
        assert await wait is f
        assert mine.get(0, f) is None and rig.cycle._early.get(0, f) is None
        rig.cycle._early = None


async def test_a_frame_tracked_early_is_not_tracked_again():
    async with Rig() as rig:
        rig.controls.tracking = True
        await rig.step(2)
        early = EarlyTracks(2)
        f = rig.sources[0].push(rig.image)
        early.put(0, f, plain.PlaneTrack("tracking", (1.0, 2.0), 0.9, (1.0, 2.0), 0), 0.004)
        assert early.get(0, f)[1] == 0.004
        assert early.get(0, rig.sources[1].push(rig.image)) is None  # another frame: not this slot's
        assert early.get(1, f) is None


CONDITIONS = ("disarmed", "watchdog_down", "drive_fault", "focus_down", "fault_latched", "stale", "lost_plane")


async def _break(rig: Rig, what: str) -> None:
    if what == "disarmed":
        rig.supervisor.stop()
    elif what == "watchdog_down":
        rig.line.fail_safe_off = True
        rig.line.safe_off()  # a failed safe off drops the line: the watchdog is not ready
    elif what == "drive_fault":
        rig.axes[2].fault("following error")
    elif what == "focus_down":
        await rig.focus.deactivate()
    elif what == "fault_latched":
        rig.supervisor.faults["planes_out_of_sync"] = "test"
    elif what == "stale":
        pass  # the next frames are old (below)
    elif what == "lost_plane":
        rig.image_1 = speckle(rig.cfg, 7)


@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(st.sets(st.sampled_from(CONDITIONS)))
@example(set())
@example({"lost_plane"})
@example({"stale"})
@example({"fault_latched"})
@example({"focus_down"})
@example({"drive_fault"})
@example({"watchdog_down"})
@example({"disarmed"})
def test_power_is_never_on_when_any_check_fails(broken):
    """Any set of failed conditions, broken in a treatment that had power on: the very next
    write is off, and power stays off; with none broken, power stays on."""

    async def scenario() -> None:
        async with Rig() as rig:
            await rig.powered()
            rig.image_1 = rig.image
            for what in sorted(broken):
                await _break(rig, what)
            n = len(rig.power.writes)
            age = rig.cycle.stale_after + 0.01 if "stale" in broken else 0.0
            for _ in range(3):
                await rig.step(images=[rig.image, rig.image_1], age_s=age)
            after = rig.power.writes[n:]
            if broken:
                assert after and all(w == (0.0, False) for w in after), (broken, after)
                assert not rig.power.powered
            else:
                assert after and all(w == (0.5, True) for w in after)

    asyncio.run(scenario())


async def test_power_is_judged_on_the_error_while_it_acts_not_on_the_frame_alone():
    """The focus moved 1.5 mm after the frames were captured (an overshoot, as a treatment run at
    30 frames/s traced): the frames' own error, at their capture, is near zero and the margin
    law alone gives full power, but the power written now acts with the focus 1.5 mm away
    (``target.acting_error``)."""
    cfg = config()
    cfg = cfg.model_copy(update={"target": cfg.target.model_copy(update={"acting_error": True})})
    async with Rig(cfg) as rig:
        await rig.powered()
        x = rig.axes[0]
        await asyncio.sleep(0.04)  # captures never go backwards
        x.setpoint = x._pos = x._pos + 1.5  # the drive is somewhere else now
        out = await rig.step(age_s=0.03)  # frames captured 30 ms ago, before it moved
        assert out.estimate.trusted and out.estimate.error_norm < 0.45  # the margin law alone: full power
        assert out.verdict.level == 0.0 and out.verdict.reasons == ("acting_error_over_limit",), out.verdict.reasons
        assert not rig.supervisor.faults
