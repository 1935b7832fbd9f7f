"""An absolute plan in the daemon over a real cycle on in-memory fakes: loading checks every
spot against the configured robot, the cycle steps the executor while IRRADIATING (the robot
to each spot through the motion path, power requested only there and judged by the verdict),
the dwell counts only what was written, STOP pauses it, and the record is evaluate's."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from drivers.base import DeviceState
from niuts_daemon.absolute_plan import spots_for_robot
from niuts_daemon.operations import Refused
from niuts_daemon.planning.plan import PlanError, PlanParams, make_plan
from niuts_daemon.robot import five_dof, kinematics, trajectory
from niuts_daemon.robot import motion as M
from niuts_daemon.write_gate import is_on
from tests.unit.niuts_daemon.cycle_rig import Rig, operations_on

# the xyz stage's focus is 60 mm below its end-effector: home's focus is (0, 0, 60). The rig's
# image never changes, so its "target" moves with the probe: the spots stay within the power
# law's limit of each other (0.9 mm) so that the monitoring's drift check holds
SPOTS = [
    {"focus_mm": [0.0, 0.0, 60.0], "level": 0.5, "duration_s": 0.3, "cooling_s": 0.1},
    {"focus_mm": [0.4, 0.0, 60.0], "level": 0.5, "duration_s": 0.3, "cooling_s": 0.1},
    {"focus_mm": [0.0, 0.4, 60.2], "level": 0.4, "duration_s": 0.3, "cooling_s": 0.0},
]


@pytest.fixture
async def ops():
    async with Rig() as rig:
        o = operations_on(rig)
        await rig.step()
        yield o


def _limits(robot):
    vmax = np.array([j.max_speed for j in robot.joints], dtype=float)
    return vmax, trajectory.accelerations(vmax, [j.max_accel for j in robot.joints])


async def _consent(ops) -> None:
    ops.controls.tracking = True
    await ops.rig.step(2)  # the first-frame templates
    await ops.arm("op")
    await ops.fire("op")


async def _until_disarmed(ops, limit_s: float = 20.0) -> list:
    """Cycles every 20 ms until the supervisor is DISARMED (the plan's end); the outcomes."""
    outs = []
    t_end = time.monotonic() + limit_s
    while ops.supervisor.mode.value != "DISARMED":
        assert time.monotonic() < t_end, ops.status()["plan"]
        outs.append(await ops.rig.step())
        await asyncio.sleep(0.02)
    return outs


def test_loading_solves_the_stage_joints_and_names_the_unreachable_spot_and_joint():
    robot = kinematics.xyz_robot().model_copy(update={"focus_in_ee_mm": [0.0, 0.0, 60.0]})
    kin = kinematics.build(robot)
    plan = spots_for_robot("p", SPOTS, robot, kin, *_limits(robot))
    assert np.allclose([s.joints for s in plan.spots], [(0.0, 0.0, 0.0), (0.4, 0.0, 0.0), (0.0, 0.4, 0.2)])
    bad = [*SPOTS[:1], {**SPOTS[1], "focus_mm": [150.0, 0.0, 60.0]}]
    with pytest.raises(
        PlanError,
        match=r"spot 1 \(focus \(150.00, 0.00, 60.00\) mm\) is unreachable for "
        r"xyz_stage: joint X = 150.000 outside its range \[-100, 100\]",
    ):
        spots_for_robot("p", bad, robot, kin, *_limits(robot))


def test_loading_for_the_5dof_robot_takes_plan_makes_poses_and_refuses_joints_that_disagree():
    robot = five_dof.robot()
    kin = kinematics.build(robot)
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    contour = np.stack([20 + 3 * np.cos(t), 3 * np.sin(t), np.full(60, 300.0)], axis=1)
    made = make_plan({0: contour}, PlanParams(duration_s=1.0, cooling_s=0.5))
    spots = [
        {
            "focus_mm": list(s.focus_mm),
            "pose": list(s.pose),
            "joints": list(s.joints),
            "level": s.level,
            "duration_s": s.duration_s,
            "cooling_s": s.cooling_s,
        }
        for s in made.spots
    ]
    plan = spots_for_robot("b", spots, robot, kin, *_limits(robot))
    assert np.allclose([s.joints for s in plan.spots], [s.joints for s in made.spots], atol=1e-9)
    wrong = [dict(spots[0], joints=[spots[0]["joints"][0], spots[0]["joints"][1] + 2.0, *spots[0]["joints"][2:]])]
    with pytest.raises(PlanError, match=r"spot 0 .*: joint J2 = .* in the plan, .* from its pose"):
        spots_for_robot("b", wrong, robot, kin, *_limits(robot))
    with pytest.raises(PlanError, match=r"spot 0 .*: five_dof_parallel needs the spot's pose"):
        spots_for_robot("b", [{**spots[0], "pose": None}], robot, kin, *_limits(robot))
    far = [{**spots[0], "pose": [90.0, 20.0, 150.0, 300.0, 0.0], "joints": None}]
    with pytest.raises(PlanError, match=r"spot 0 .* is unreachable for five_dof_parallel"):
        spots_for_robot("b", far, robot, kin, *_limits(robot))


async def test_refused_while_armed_and_fire_needs_tracking_and_no_following(ops):
    ops.load_absolute_plan("p", SPOTS)
    await ops.arm("op")
    with pytest.raises(Refused, match=r"cannot be loaded while ARMED: stop first"):
        ops.load_absolute_plan("p", SPOTS)
    with pytest.raises(Refused, match="tracking is off: the absolute plan's image monitoring needs the target"):
        await ops.fire("op")
    ops.controls.tracking = True
    ops.controls.following = True
    with pytest.raises(Refused, match="following is on: follow off first"):
        await ops.fire("op")
    ops.stop("op")
    with pytest.raises(Refused, match=r"spot 1 .*joint Z = 60.000 outside its range \[-50, 50\]"):
        ops.load_absolute_plan("p", [SPOTS[0], {**SPOTS[1], "focus_mm": [0.0, 0.0, 120.0]}])
    assert ops.controls.absolute is not None and ops.controls.absolute.plan.spots[1].focus_mm == (0.4, 0.0, 60.0)
    ops.load_plan("rel", [{"offset_mm": [0.0, 0.0, 0.0], "level": 0.5, "dwell_s": 1.0}])
    assert ops.controls.absolute is None and ops.status()["plan"]["name"] == "rel"  # a relative plan replaces it
    dropped = dict(ops.svc.audited)["plan_dropped"]  # and the treatment record keeps what it had delivered
    assert dropped["plan"] == "p" and [r["delivered_s"] for r in dropped["delivered"]["spots"]] == [0.0, 0.0, 0.0]


async def test_the_cycle_treats_every_spot_for_its_duration_where_it_is(ops):
    rig = ops.rig
    ops.load_absolute_plan("p", SPOTS)
    st = ops.status()["plan"]
    assert st["kind"] == "absolute" and st["spots"] == 3 and st["spot"] == 0 and not st["running"]
    for a in rig.axes:  # as the daemon starts: the drives are enabled by fire (as by follow on, or a move)
        await a.deactivate()
    await _consent(ops)
    assert all(a.state is DeviceState.ACTIVE for a in rig.axes)
    outs = await _until_disarmed(ops)
    run = ops.controls.absolute
    assert run.executor.phase.value == "done" and ops.status()["plan"]["done"] == 3
    q_on = [np.asarray(o.q) for o in outs if is_on(o.verdict)]
    assert q_on, "power never came on"
    spots_q = [np.asarray(s.joints) for s in run.plan.spots]
    for q in q_on:  # power only where a spot is: never while moving between them
        assert min(float(np.max(np.abs(q - sq))) for sq in spots_q) <= M.TOLERANCE
    rec = ops.plan_record()
    for r, s in zip(rec["spots"], SPOTS, strict=True):
        assert s["duration_s"] <= r["delivered_s"] <= s["duration_s"] + 0.1  # within one interval
        assert np.allclose(r["focus_mm"], s["focus_mm"], atol=0.01)
        assert r["energy_level_s"] == pytest.approx(s["level"] * r["delivered_s"], abs=2e-6)
    assert np.allclose([a.actual()[0] for a in rig.axes], spots_q[-1], atol=M.TOLERANCE)
    events = [e for e, _ in ops.svc.audited]
    assert events.count("spot_done") == 3 and "plan_complete" in events
    done = dict(ops.svc.audited)["plan_complete"]
    assert done["delivered"]["spots"][2]["delivered_s"] == rec["spots"][2]["delivered_s"]
    with pytest.raises(Refused, match="plan 'p' is done: load a plan"):
        await ops.arm("op")
        await ops.fire("op")


async def test_stop_pauses_the_plan_and_fire_resumes_it_without_crediting_the_pause(ops):
    rig = ops.rig
    ops.load_absolute_plan("p", SPOTS)
    await _consent(ops)
    run = ops.controls.absolute
    t_end = time.monotonic() + 10
    while run.executor.records[0].delivered_s < 0.1:  # into the first spot's dwell
        assert time.monotonic() < t_end
        await rig.step()
        await asyncio.sleep(0.02)
    with pytest.raises(Refused, match="absolute plan 'p' is moving the robot: stop first"):
        await ops.follow(True)
    ops.stop("op")
    before = run.executor.records[0].delivered_s
    sent = [len(a.commands) for a in rig.axes]
    for _ in range(10):
        out = await rig.step()
        assert not is_on(out.verdict)
    assert [len(a.commands) for a in rig.axes] == sent  # paused: no setpoints
    assert run.executor.records[0].delivered_s == before and not ops.status()["plan"]["running"]
    await asyncio.sleep(0.3)
    await ops.arm("op")
    await ops.fire("op")
    await _until_disarmed(ops)
    assert run.executor.phase.value == "done"
    assert all(0.3 <= r.delivered_s <= 0.4 for r in run.executor.records)


async def test_the_verdict_stays_the_last_word_the_executor_only_requests(ops):
    """The executor requests power at its spot, but a condition of the verdict fails (the
    focus link is down): nothing is written on, and nothing is credited."""
    rig = ops.rig
    ops.load_absolute_plan("p", SPOTS)
    await _consent(ops)
    await rig.focus.deactivate()  # the HIFU driver's focus link not active: the verdict forbids power
    requested = False
    for _ in range(60):
        out = await rig.step()
        run = ops.controls.absolute
        requested |= run.last is not None and run.last.level > 0
        assert not is_on(out.verdict) and "drive_not_ok" in out.verdict.reasons
        await asyncio.sleep(0.02)
    assert requested and run.executor.records[0].delivered_s == 0.0


async def test_a_per_spot_reference_is_cut_at_each_settled_spot_before_its_power():
    """``target.plan_reference = "spot"``: spots 3 mm apart (the rig's image moves with the
    probe, so from the plan's start its target seems to move 3 mm: the drift check would hold
    their power back for ever) are each monitored against the templates cut once the spot has
    settled; no power is asked for in the cycle that takes them, and every spot is delivered."""

    from tests.unit.niuts_daemon.cycle_rig import config

    cfg = config()
    cfg = cfg.model_copy(update={"target": cfg.target.model_copy(update={"plan_reference": "spot"})})
    spots = [dict(s, focus_mm=[3.0 * i, 0.0, 60.0]) for i, s in enumerate(SPOTS)]
    async with Rig(cfg) as rig:
        o = operations_on(rig)
        await rig.step()
        o.load_absolute_plan("p", spots)
        run = o.controls.absolute
        assert run.per_spot_reference
        cuts = []
        cut = rig.cycle.tracking.cut

        def counting(frames):
            cuts.append(run.executor.spot)
            cut(frames)

        rig.cycle.tracking.cut = counting  # type: ignore[method-assign]
        o.controls.tracking = True
        await rig.step(2)
        await o.arm("op")
        await o.fire("op")
        outs = []
        t_end = time.monotonic() + 20
        while o.supervisor.mode.value != "DISARMED":
            assert time.monotonic() < t_end, o.status()["plan"]
            outs.append(await rig.step())
            assert not (run.recut and is_on(outs[-1].verdict))
            await asyncio.sleep(0.02)
        assert run.executor.phase.value == "done"
        assert cuts[0] == 0 and cuts[1:] == [0, 1, 2]  # track on's, then one per settled spot
        rec = o.plan_record()
        assert all(
            s["duration_s"] <= r["delivered_s"] <= s["duration_s"] + 0.1
            for r, s in zip(rec["spots"], spots, strict=True)
        )


def test_the_request_and_ctl_read_an_absolute_plan_file(tmp_path):
    import json

    from niuts_daemon.operator import requests as P
    from niuts_daemon.operator.client import _load_plan, render_status
    from niuts_daemon.planning.plan import write_plan

    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    contour = np.stack([20 + 3 * np.cos(t), 3 * np.sin(t), np.full(60, 300.0)], axis=1)
    path = tmp_path / "plan.toml"
    write_plan(path, make_plan({0: contour}, PlanParams()))
    body = _load_plan(str(path))
    assert body["format"] == "niuts-absolute-plan" and set(body["spots"][0]) == {
        "focus_mm",
        "level",
        "duration_s",
        "cooling_s",
        "pose",
        "joints",
        "plane",
    }
    line = json.dumps({"id": 1, "cmd": "plan", **body}).encode()
    assert len(line) < 16384
    req = P.parse_request(line)
    assert isinstance(req, P.AbsolutePlan) and len(req.spots) == len(body["spots"])
    with pytest.raises(P.RequestError, match=r"plan: spots.0.duration_s: Input should be greater than 0"):
        P.parse_request(json.dumps({"cmd": "plan", **body, "spots": [{**body["spots"][0], "duration_s": 0}]}).encode())
    with pytest.raises(P.RequestError, match=r"plan: format: Input should be 'niuts-absolute-plan'"):
        P.parse_request(json.dumps({"cmd": "plan", **body, "format": "x"}).encode())
    with pytest.raises(P.RequestError, match="spots.0.level"):  # the relative plans' errors as before
        P.parse_request(b'{"cmd": "plan", "spots": [{"offset_mm": [0,0,0], "level": 1.5, "dwell_s": 1}]}')
    assert P.parse_request(b'{"id": 2, "cmd": "plan_record"}').cmd == "plan_record"
    st = {
        "name": "p",
        "kind": "absolute",
        "spots": 3,
        "done": 1,
        "spot": 1,
        "phase": "irradiate",
        "running": True,
        "delivered_s": 0.4,
        "duration_s": 3.0,
        "why": "irradiating",
        "monitor": "holds",
    }
    assert "plan 'p' (absolute): spot 2/3 irradiate, 0.4/3.0 s delivered, 1/3 spots done" in render_status({"plan": st})


async def test_no_power_while_the_tracked_target_is_off_where_it_was_at_the_start(ops):
    """The rig's image never changes, so its tracked target moves with the probe: a spot 2 mm
    from the first takes the target 2 mm from where it was when the plan began. A static
    plan's target that moved gets no power there (the monitoring says why), and the first
    spot, where it had not moved, got its full dwell."""
    rig = ops.rig
    far = {"focus_mm": [2.0, 0.0, 60.0], "level": 0.5, "duration_s": 0.3, "cooling_s": 0.0}
    ops.load_absolute_plan("p", [SPOTS[0], far])
    await _consent(ops)
    run = ops.controls.absolute
    t_end = time.monotonic() + 10
    while not (run.executor.spot == 1 and run.executor.phase.value == "irradiate"):
        assert time.monotonic() < t_end, ops.status()["plan"]
        await rig.step()
        await asyncio.sleep(0.02)
    for _ in range(20):
        out = await rig.step()
        assert not is_on(out.verdict)
        await asyncio.sleep(0.02)
    st = ops.status()["plan"]
    assert st["monitor"].startswith("the target moved 2.00 mm from where it was at the plan's start"), st
    assert st["why"] == "image monitoring does not hold" and st["delivered_s"] == 0.0
    assert run.executor.records[0].delivered_s >= 0.3


async def test_an_off_through_the_trip_line_between_cycles_ends_the_credit_there(ops):
    """Power written on, then cut through the trip line before the next cycle (the early
    per-plane screen does that): the interval counts only up to the cut."""
    rig = ops.rig
    ops.load_absolute_plan("p", SPOTS)
    await _consent(ops)
    run = ops.controls.absolute
    t_end = time.monotonic() + 10
    while not is_on(rig.cycle.latest.verdict):
        assert time.monotonic() < t_end, ops.status()["plan"]
        await rig.step()
        await asyncio.sleep(0.02)
    before = run.executor.records[0].delivered_s
    t_written = rig.cycle.latest.t_end
    await asyncio.sleep(0.01)
    rig.cycle._off_now("test: a plane lost")
    await asyncio.sleep(0.04)
    await rig.step()
    got = run.executor.records[0].delivered_s - before
    assert got == pytest.approx(rig.cycle.off_sent_at - t_written, abs=1e-6)
    interval = rig.cycle.latest.t_start - t_written  # what the whole interval would have credited
    assert 0.0 < got < interval - 0.03, (got, interval)


async def test_the_cycle_plans_no_motion_fire_and_the_load_checked_the_ways(ops, monkeypatch):
    """The way to each spot was checked and timed when the plan was loaded (from the spot
    before) and by fire (from where the robot is): the cycle only steps them."""
    from niuts_daemon.absolute_plan import AbsoluteRun

    planned = []
    real = AbsoluteRun._plan

    def counted(self, q, spot):
        planned.append(spot)
        return real(self, q, spot)

    monkeypatch.setattr(AbsoluteRun, "_plan", counted)
    ops.load_absolute_plan("p", SPOTS)
    run = ops.controls.absolute
    assert [leg is None for leg in run.legs] == [True, False, False]
    await _consent(ops)
    assert planned == [0]  # fire: from the robot's joints to the first spot
    await _until_disarmed(ops)
    assert run.executor.phase.value == "done" and planned == [0]  # the cycle planned nothing


# -- the check against the planning scan (niuts_daemon.planning.registration), gating the cycle --


def _scan_file(tmp_path):
    from niuts_daemon.volume.io import Volume, write_volume

    path = tmp_path / "scan.nrrd"
    data = np.random.default_rng(1).integers(1, 255, (20, 20, 20), dtype=np.uint8)
    write_volume(path, Volume(data, np.array([-5.0, -5.0, 50.0]), np.array([0.5, 0.5, 0.5])))
    return path


@pytest.mark.parametrize("plan_reference", ["plan_start", "spot"])
async def test_no_power_at_a_spot_until_its_own_frame_was_checked_against_the_planning_scan(
    tmp_path, monkeypatch, plan_reference
):
    """The registration stubbed to answer from a script (it has its own tests): every spot is
    checked on a frame of its settled pose before any power there; its reference is taken in the
    very cycle of a check that held; a failed or a crashing check holds power back, naming why."""
    import niuts_daemon.absolute_plan as ap
    from niuts_daemon.planning.registration import PlanMatch
    from tests.unit.niuts_daemon.cycle_rig import config

    answer = {"mode": "ok"}
    checks: list[tuple[int, str]] = []

    def fake(vol, image, roi, p2b, spacing, search_mm, min_score, budget_mm):
        run = o.controls.absolute
        checks.append((run.executor.spot, run.executor.phase.value))
        if answer["mode"] == "raise":
            raise np.linalg.LinAlgError("Singular matrix")
        if answer["mode"] == "moved":
            return PlanMatch(0.95, np.array([2.5, 0.0, 0.0]), "the tissue moved 2.50 mm from the planning scan")
        return PlanMatch(0.99, np.zeros(3))

    monkeypatch.setattr(ap, "match_planning", fake)
    cfg = config()
    cfg = cfg.model_copy(update={"target": cfg.target.model_copy(update={"plan_reference": plan_reference})})
    async with Rig(cfg) as rig:
        o = operations_on(rig)
        await rig.step()
        o.load_absolute_plan("p", SPOTS, str(_scan_file(tmp_path)))
        run = o.controls.absolute
        assert o.status()["plan"]["planning_scan"] == {
            "volume": str(tmp_path / "scan.nrrd"), "checked": False, "score": None, "moved_mm": None, "why": ""
        }  # fmt: skip
        refs: list[int] = []
        real_monitor = run.monitor

        real_apply = run.apply_planning

        def monitor(*a, **kw):
            had_ref = run.target_ref is not None
            ok = real_monitor(*a, **kw)
            assert had_ref == (run.target_ref is not None), "the monitoring took a reference: only a check may"
            return ok

        def apply(match, target, epoch):
            before = None if run.target_ref is None else run.target_ref.copy()
            applied = real_apply(match, target, epoch)
            if (
                applied
                and run.target_ref is not None
                and (before is None or not np.array_equal(before, run.target_ref))
            ):
                refs.append(run.executor.spot)  # a reference taken (again)
            return applied

        run.monitor = monitor  # type: ignore[method-assign]
        run.apply_planning = apply  # type: ignore[method-assign]
        await _consent(ops=o)
        outs = await _until_disarmed(o)
        assert run.executor.phase.value == "done"
        for spot in range(len(SPOTS)):  # every spot checked while settled there, and its reference taken
            assert (spot, "irradiate") in checks, checks
        assert sorted(set(refs)) == ([0, 1, 2] if plan_reference == "spot" else [0]), refs
        assert all(p == "irradiate" for _, p in checks)  # never while moving
        on = [x for x in outs if is_on(x.verdict)]
        assert on
        # a failing check, then one that raises: no power, and the status says why
        for mode, why in (("moved", "planning scan: the tissue moved 2.50 mm"), ("raise", "could not be made")):
            answer["mode"] = mode
            o.load_absolute_plan("p", SPOTS, str(tmp_path / "scan.nrrd"))
            run2 = o.controls.absolute
            await o.arm("op")
            await o.fire("op")
            outs, at_spot = [], 0
            t_end = time.monotonic() + 10
            while at_spot < 30:  # settled at spot 0, and 30 cycles there (checked again each second)
                assert time.monotonic() < t_end, o.status()["plan"]
                outs.append(await rig.step())
                at_spot += run2.executor.phase.value == "irradiate"
                await asyncio.sleep(0.02)
            assert not any(is_on(x.verdict) for x in outs)
            assert run2.executor.spot == 0 and why in run2.monitor_why, run2.monitor_why
            o.stop("op")
            await rig.step()


async def test_a_planning_scan_that_is_not_a_sane_volume_is_refused_naming_why(ops, tmp_path):
    from niuts_daemon.volume.io import Volume, write_volume

    bad = tmp_path / "flat.mha"
    write_volume(bad, Volume(np.ones((4, 4, 4), np.uint8), np.zeros(3), np.array([0.0, 0.5, 0.5])))
    with pytest.raises(Refused, match=r"planning scan '.*flat.mha': voxel spacing \[0.0, 0.5, 0.5\]"):
        ops.load_absolute_plan("p", SPOTS, str(bad))
    junk = tmp_path / "junk.nrrd"
    junk.write_bytes(b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 9 9 9\nencoding: gzip\n\n\x1f\x8b garbage")
    with pytest.raises(Refused, match=r"planning scan '.*junk.nrrd' cannot be read"):
        ops.load_absolute_plan("p", SPOTS, str(junk))
    assert ops.controls.absolute is None


async def test_the_spot_reference_is_taken_only_on_a_checked_frame_and_a_move_since_counts(ops, tmp_path, monkeypatch):
    """Between the check and the reference no move may fall: a cycle whose frame was not checked
    cannot take the reference (it asks for a check on the next frame); after the reference the
    move measured by the check counts with the drift against the budget."""
    import niuts_daemon.absolute_plan as ap
    from niuts_daemon.planning.registration import PlanMatch

    moved = {"mm": np.zeros(3)}
    monkeypatch.setattr(ap, "match_planning", lambda *a: PlanMatch(0.99, moved["mm"].copy()))
    ops.load_absolute_plan("p", SPOTS, str(_scan_file(tmp_path)))
    run = ops.controls.absolute
    run.per_spot_reference = True
    view = [(np.zeros((4, 4), np.uint8), (0, 0, 4, 4), np.eye(4), (0.3, 0.3))]
    here = np.array([0.0, 0.0, 60.0])

    def monitor(target):
        return run.monitor(True, (True,), 0.9, 0.6, target, 1.9)

    run.check_planning(view, 3.9, 0.5, 1.9, None)  # a frame whose target was not trusted
    assert run.target_ref is None
    assert not monitor(here + [0.5, 0, 0])  # trusted now, but this frame was not checked
    assert run.target_ref is None and run.plan_check_pending and "waits for a frame checked" in run.monitor_why
    moved["mm"] = np.array([0.5, 0.0, 0.0])  # the check on the next frame sees the move
    run.check_planning(view, 3.9, 0.5, 1.9, here + [0.5, 0, 0])
    assert np.allclose(run.target_ref, here + [0.5, 0, 0])  # the checked frame's target
    assert monitor(here + [0.5, 0, 0])
    assert monitor(here + [1.8, 0, 0])  # 1.3 mm of drift + 0.5 since the scan: within 1.9
    assert not monitor(here + [2.0, 0, 0]) and "and 0.50 mm from the planning scan before" in run.monitor_why
    # a recheck (a waiting spot) takes the reference again, on its own frame: no move counted twice
    moved["mm"] = np.array([1.0, 0.0, 0.0])
    run.check_planning(view, 3.9, 0.5, 1.9, here + [1.5, 0, 0])
    assert monitor(here + [1.5, 0, 0]) and np.allclose(run.target_ref, here + [1.5, 0, 0])
    # a result made before the spot's check was reset (a new spot, a pause) is dropped
    stale = run.check_epoch
    run.pause()
    assert not run.apply_planning(PlanMatch(0.99, np.zeros(3)), here, stale) and run.plan_match is None
    # two planes: the moves each sees (its projection) make one 3-D move
    moved["mm"] = np.array([0.0, 0.0, 1.2])
    side = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])  # a plane whose normal is base x
    both = [view[0], (view[0][0], view[0][1], side, (0.3, 0.3))]
    calls = iter([np.array([1.2, 0.0, 0.0]), np.array([0.0, 0.0, 1.2])])  # x seen by one, z by the other
    monkeypatch.setattr(ap, "match_planning", lambda *a: PlanMatch(0.99, next(calls)))
    run.check_planning(both, 3.9, 0.5, 1.5, here)  # each plane's 1.2 mm is within 1.5; the move, 1.70 mm, is not
    assert np.allclose(run.plan_match.displacement_mm, [1.2, 0.0, 1.2])
    assert run.plan_match.ok is False and "moved 1.70 mm" in run.plan_match.why, run.plan_match
