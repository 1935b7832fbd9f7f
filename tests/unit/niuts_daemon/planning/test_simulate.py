"""A plan executed on the simulated 5-DOF robot, judged on where power truly went."""

from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.planning.evaluate import delivered_from_file, evaluate
from niuts_daemon.planning.plan import PlanParams, make_plan, write_plan
from niuts_daemon.planning.segmentation import segment
from niuts_daemon.planning.simulate import simulate
from tests.unit.niuts_daemon.planning.conftest import LESION, anchors_px


@pytest.fixture(scope="module")
def case(breast):
    vol, _ = breast
    k0 = int(round((LESION.center[2] - vol.origin[2]) / vol.spacing[2]))
    seg = segment(vol, {k0: anchors_px(vol, LESION, k0)})
    contours = {k: seg.contour_mm(k) for k in seg.contours}
    return contours, make_plan(contours, PlanParams(duration_s=1.0, cooling_s=0.5))


def test_executed_plan_meets_the_goals_from_the_true_positions(case, tmp_path):
    contours, plan = case
    res = simulate(plan, noise_mm=0.2, dropouts=((5.0, 2.0),))
    assert res.executor.phase.value == "done"
    for rec, spot in zip(res.truth["spots"], plan.spots, strict=True):
        assert rec["delivered_s"] == pytest.approx(spot.duration_s, abs=0.04)
        assert np.linalg.norm(np.subtract(rec["focus_mm"], spot.focus_mm)) < 0.5
    (tmp_path / "truth.json").write_text(json.dumps(res.truth))
    t = evaluate(plan, contours, delivered_from_file(tmp_path / "truth.json", plan)).totals
    assert t["fnr_percent"] <= 5.0 and t["centroid_deviation_mm_max"] <= 1.0
    assert res.power_on_s == pytest.approx(sum(s.duration_s for s in plan.spots), abs=0.04 * len(plan.spots))


def test_noise_beyond_the_tolerance_delivers_nothing_rather_than_off_target(case):
    _, plan = case
    res = simulate(plan, noise_mm=3.0, t_max=60.0)
    assert res.executor.phase.value != "done"
    for rec, spot in zip(res.truth["spots"], plan.spots, strict=True):
        if rec["focus_mm"] is not None:  # whatever was delivered was near its spot
            assert np.linalg.norm(np.subtract(rec["focus_mm"], spot.focus_mm)) < 1.0


def test_cli_plan_simulate(case, tmp_path, niuts):
    _, plan = case
    write_plan(tmp_path / "p.toml", plan)
    cmd = ["plan", "simulate", "--plan", tmp_path / "p.toml"]
    r = niuts(*cmd, "--out", tmp_path / "t.json", "--dropout", "2,1")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["phase"] == "done"
    assert len(json.loads((tmp_path / "t.json").read_text())["spots"]) == len(plan.spots)
    bad = niuts(*cmd, "--out", tmp_path / "x.json", "--dropout", "2")
    assert bad.returncode == 2 and "START_S,LENGTH_S" in bad.stderr
