"""The plan executor: move, settle, irradiate (dwell counted only while power was on), cool, next."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from niuts_daemon.planning.evaluate import delivered_from_file, evaluate
from niuts_daemon.planning.execute import ExecParams, Observation, Phase, PlanExecutor
from niuts_daemon.planning.plan import PlanParams, make_plan, write_plan

DT = 0.05


def _disc_plan(duration=1.0, cooling=0.5):
    t = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    contour = np.stack([20 + 4 * np.cos(t), 4 * np.sin(t), np.full(90, 300.0)], axis=1)
    return make_plan({0: contour}, PlanParams(duration_s=duration, cooling_s=cooling)), {0: contour}


def _run(plan, monitor=lambda t: True, jitter=lambda t: 0.0, speed=20.0, t_max=200.0, params=None):
    """A robot whose focus goes straight to its target at `speed` mm/s; power is on in the next
    interval only if requested and the interlocks would allow it (monitor ok, focus in tolerance)."""
    ex = PlanExecutor(plan, params or ExecParams())
    focus = np.array([20.0, 0.0, 290.0])
    target = None
    power = False
    t = 0.0
    log = []
    while t < t_max:
        err_vec = np.array([jitter(t), 0.0, 0.0])
        obs = Observation(t, tuple(focus + err_vec), monitor(t), power)
        cmd = ex.step(obs)
        if cmd.phase in (Phase.DONE, Phase.ABORTED):
            return ex, log
        spot = plan.spots[cmd.spot]
        target = np.asarray(spot.focus_mm)
        err = float(np.linalg.norm(focus + err_vec - target))
        log.append((t, cmd, obs.monitor_ok, err))
        power = cmd.level > 0 and obs.monitor_ok and err <= ex.p.tolerance_mm
        step = target - focus
        n = np.linalg.norm(step)
        focus = focus + (step if n <= speed * DT else step / n * speed * DT)
        t += DT
    return ex, log


def test_every_spot_gets_its_duration_at_its_position():
    plan, contours = _disc_plan()
    ex, log = _run(plan)
    assert ex.phase == Phase.DONE
    for rec, spot in zip(ex.records, plan.spots, strict=True):
        assert rec.delivered_s == pytest.approx(spot.duration_s, abs=DT + 1e-9)
        assert np.allclose(rec.focus_mm(), spot.focus_mm, atol=1e-6)
    # spots in plan order, each cooled before the next
    order = [c.spot for _, c, _, _ in log]
    assert order == sorted(order)


def test_dwell_pauses_while_monitoring_fails_and_power_is_never_requested_then():
    plan, _ = _disc_plan(duration=2.0)
    ex, log = _run(plan, monitor=lambda t: not (3.0 <= t % 10 < 5.0))
    assert ex.phase == Phase.DONE
    assert all(r.delivered_s == pytest.approx(2.0, abs=DT + 1e-9) for r in ex.records)
    assert not any(c.level > 0 and not ok for _, c, ok, _ in log)


@settings(max_examples=25, deadline=None)
@given(
    drop=st.lists(st.tuples(st.floats(0, 60), st.floats(0.05, 3)), max_size=5),
    wobble=st.floats(0, 1.5),
    period=st.floats(0.3, 5),
)
def test_power_is_requested_only_irradiating_in_tolerance_with_monitoring(drop, wobble, period):
    plan, _ = _disc_plan(duration=0.5, cooling=0.2)

    def monitor(t):
        return not any(a <= t < a + d for a, d in drop)

    ex, log = _run(plan, monitor=monitor, jitter=lambda t: wobble * np.sin(2 * np.pi * t / period), t_max=150)
    for _, c, ok, err in log:
        if c.level > 0:
            assert c.phase == Phase.IRRADIATE and ok and err <= ex.p.tolerance_mm
    for r in ex.records:  # never more than the duration (plus the one interval in which it ends)
        assert r.delivered_s <= r.planned_s + DT + 1e-9


def test_a_move_that_never_arrives_aborts_naming_the_spot():
    plan, _ = _disc_plan()
    ex, _ = _run(plan, speed=0.0, params=ExecParams(move_timeout_s=2.0))
    assert ex.phase == Phase.ABORTED and ex.reason.startswith("spot 0:")
    assert ex.abort("operator stop").level == 0.0


def test_the_delivered_record_feeds_the_evaluation(tmp_path):
    plan, contours = _disc_plan()
    ex, _ = _run(plan)
    write_plan(tmp_path / "plan.toml", plan)
    ex.write_delivered(tmp_path / "delivered.json")
    delivered = delivered_from_file(tmp_path / "delivered.json", plan)
    t = evaluate(plan, contours, delivered).totals
    assert t["spots_delivered"] == len(plan.spots) and t["fnr_percent"] <= 5.0
    # a plan cut short: the spots after the stop count as not delivered
    ex2 = PlanExecutor(plan)
    ex2.records[0].delivered_s = plan.spots[0].duration_s
    ex2.records[0].focus_sum = np.asarray(plan.spots[0].focus_mm) * plan.spots[0].duration_s
    ex2.write_delivered(tmp_path / "cut.json")
    cut = evaluate(plan, contours, delivered_from_file(tmp_path / "cut.json", plan)).totals
    assert cut["spots_delivered"] == 1 and cut["fnr_percent"] > t["fnr_percent"]


def _at_spot(plan, ex, t0=0.0):
    """Step the executor at its first spot until it irradiates; returns the time reached."""
    f = plan.spots[0].focus_mm
    t = t0
    while ex.phase != Phase.IRRADIATE:
        ex.step(Observation(t, f, True, False))
        t += DT
    return t


def test_an_interval_counts_at_most_max_interval_and_carries_its_energy():
    """A late cycle (0.5 s since the last step, power written on before it) is credited only
    max_interval_s: the cycle's off path has cut the power of a late cycle by then."""
    plan, _ = _disc_plan(duration=2.0)
    ex = PlanExecutor(plan, ExecParams(max_interval_s=0.1))
    t = _at_spot(plan, ex)
    f = plan.spots[0].focus_mm
    ex.step(Observation(t, f, True, False))  # the first request: power on from here
    ex.step(Observation(t + 0.05, f, True, True, 0.5))
    ex.step(Observation(t + 0.55, f, True, True, 0.5))  # 0.5 s late
    rec = ex.records[0]
    assert rec.delivered_s == pytest.approx(0.05 + 0.1)
    assert rec.energy_level_s == pytest.approx(0.5 * 0.15)
    assert ex.delivered_json()["spots"][0]["energy_level_s"] == pytest.approx(0.075)


def test_resume_credits_nothing_of_the_pause_and_settles_again():
    plan, _ = _disc_plan(duration=2.0)
    ex = PlanExecutor(plan)
    t = _at_spot(plan, ex)
    f = plan.spots[0].focus_mm
    assert ex.step(Observation(t, f, True, False)).level > 0
    ex.resume(t + 20.0)  # stopped, then fired again 20 s later
    assert ex.phase == Phase.MOVE
    cmd = ex.step(Observation(t + 20.0, f, True, True, 0.5))  # "on" since the last step: nothing counts
    assert ex.records[0].delivered_s == 0.0 and cmd.level == 0.0 and cmd.phase == Phase.SETTLE
    assert ex.completed() == 0 and not ex.finished


def test_power_cut_during_an_interval_is_credited_only_until_the_cut():
    plan, _ = _disc_plan(duration=2.0)
    ex = PlanExecutor(plan)
    t = _at_spot(plan, ex)
    f = plan.spots[0].focus_mm
    ex.step(Observation(t, f, True, False))
    ex.step(Observation(t + 0.06, f, True, True, 0.5, on_s=0.02))  # off 20 ms into the 60 ms interval
    assert ex.records[0].delivered_s == pytest.approx(0.02)
    assert ex.records[0].energy_level_s == pytest.approx(0.01)


def test_evaluate_reads_the_daemons_treatment_record_its_last_delivered_record(tmp_path):
    import json

    plan, _ = _disc_plan()
    ex, _ = _run(plan)
    lines = [
        {"event": "session_start"},
        {"event": "plan_dropped", "delivered": {"spots": [{"delivered_s": 0.0}]}},
        {"event": "spot_done", "index": 0},
        {"event": "plan_complete", "delivered": ex.delivered_json()},
    ]
    path = tmp_path / "treatment-x.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    got = delivered_from_file(path, plan)
    assert len(got) == len(plan.spots) and all(d.delivered_s >= d.planned_s - DT for d in got)
