"""Spot plans (grid, margin, reachable 5-DOF poses, order, file) and their evaluation (eq. 8, Table 6)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.planning.evaluate import Delivered, evaluate, figure
from niuts_daemon.planning.plan import (
    RES_MM,
    PlanError,
    PlanParams,
    make_plan,
    nearest_contour,
    order_short,
    plane_region,
    read_plan,
    write_plan,
)
from niuts_daemon.planning.segmentation import segment
from niuts_daemon.robot import five_dof
from tests.unit.niuts_daemon.planning.conftest import LESION, anchors_px

KIN = five_dof.FiveDofParallel(five_dof.robot())


def _circle(c, r, z, n=90):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.full(n, z)], axis=1)


@pytest.fixture(scope="module")
def contours(breast):
    vol, _ = breast
    k0 = int(round((LESION.center[2] - vol.origin[2]) / vol.spacing[2]))
    seg = segment(vol, {k0: anchors_px(vol, LESION, k0)})
    return {k: seg.contour_mm(k) for k in seg.contours}


def test_spots_fill_the_expanded_contour_on_a_grid_with_reachable_poses(contours):
    plan = make_plan(contours, PlanParams(fill_gaps=False))
    assert plan.planes_z_mm == pytest.approx((300.0,), abs=0.3)  # one plane: the lesion is 10 mm high
    f = np.array([s.focus_mm for s in plan.spots])
    assert len(f) >= 10
    # a 3.5 mm grid: every pairwise offset is a multiple of 3.5 mm along x and y
    off = (f[:, None, :2] - f[None, :, :2]) / 3.5
    assert np.allclose(off, np.rint(off), atol=1e-6)
    for s in plan.spots:
        pose = KIN.pose(s.joints)  # forward kinematics of the stored joints gives back the spot
        assert np.allclose(pose[[1, 2, 3]], s.focus_mm, atol=1e-6) and pose[0] == pytest.approx(90.0)
        KIN.check(np.asarray(s.joints))
        assert s.beam == pytest.approx((0.0, 0.0, 1.0))
    # every spot lies inside the lesion contour grown by the 1 mm margin
    mask, org = plane_region(nearest_contour(contours, 300.0)[:, :2], 1.0, 5.0)
    ij = np.rint((f[:, :2] - org) / RES_MM).astype(int)
    assert mask[ij[:, 1], ij[:, 0]].all()
    # and a grid point just outside the grown region would not be: the grid is not padded
    assert not mask[0, 0]


def test_gap_spots_cover_the_rim_that_the_grid_misses(contours):
    grid = make_plan(contours, PlanParams(fill_gaps=False))
    full = make_plan(contours, PlanParams())
    e_grid, e_full = evaluate(grid, contours).totals, evaluate(full, contours).totals
    assert len(full.spots) > len(grid.spots)
    assert len(full.spots) <= 2 * len(grid.spots)
    assert e_full["fnr_percent"] <= 1.0 < e_grid["fnr_percent"]
    for s in full.spots:
        KIN.check(np.asarray(s.joints))


def test_order_is_short():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 30, (25, 2))
    r = order_short(pts)
    assert sorted(r.tolist()) == list(range(25))
    length = np.linalg.norm(np.diff(pts[r], axis=0), axis=1).sum()
    random_len = np.mean([np.linalg.norm(np.diff(pts[rng.permutation(25)], axis=0), axis=1).sum() for _ in range(20)])
    assert length < 0.4 * random_len


def test_unreachable_spot_refuses_the_plan_naming_spot_and_joint():
    far = {0: _circle((-22.0, 0.0), 4.0, 300.0)}  # J5 runs out of range at x = -20 mm
    with pytest.raises(PlanError, match=r"spot \d+ .*unreachable: joint J5 = .* outside its range"):
        make_plan(far, PlanParams(margin_mm=0.0))
    low = {0: _circle((20.0, 0.0), 4.0, 200.0)}  # too low for an upright beam
    with pytest.raises(PlanError, match=r"spot 0 .*unreachable: joint B would be at or below the slider rail"):
        make_plan(low, PlanParams())


def test_plan_file_round_trip_and_relative_plans_are_refused(contours, tmp_path):
    plan = make_plan(contours, PlanParams(level=0.4, duration_s=2.5, cooling_s=5.0))
    write_plan(tmp_path / "p.toml", plan)
    back = read_plan(tmp_path / "p.toml")
    assert back.spots == plan.spots and back.params == plan.params
    assert back.spots[0].level == 0.4 and back.spots[0].cooling_s == 5.0
    rel = tmp_path / "rel.toml"
    rel.write_text('name = "stone-1"\n[[spots]]\noffset_mm = [0.0, 0.0, 0.0]\nlevel = 0.5\ndwell_s = 3.0\n')
    with pytest.raises(PlanError, match="not an absolute plan"):
        read_plan(rel)


def test_evaluation_of_a_known_geometry():
    # a 2 mm disc treated by one 5 mm spot at its centre: nothing missed, 0.5 mm overshoot all round
    disc = {0: _circle((10.0, 5.0), 2.0, 300.0, n=360)}
    plan = make_plan(disc, PlanParams(margin_mm=0.0))
    assert len(plan.spots) == 1 and plan.spots[0].focus_mm[:2] == pytest.approx((10.0, 5.0), abs=0.1)
    ev = evaluate(plan, disc).planes[0].figures
    assert ev["fnr_percent"] == 0.0 and ev["completion_percent"] == 100.0
    assert ev["overshoot_mm_mean"] == pytest.approx(0.5, abs=0.12)
    assert ev["centroid_deviation_mm"] < 0.1
    assert ev["planned_area_mm2"] == pytest.approx(np.pi * 4, rel=0.05)
    # delivered 0.4 mm off: still covered (2.4 < 2.5 mm), the centroid follows
    off = evaluate(plan, disc, [Delivered((10.4, 5.0, 300.0), 3.0, 3.0)]).planes[0].figures
    assert off["centroid_deviation_mm"] == pytest.approx(0.4, abs=0.05) and off["fnr_percent"] == 0.0
    # 1 mm off: the far edge (3 mm from the spot) is missed
    off1 = evaluate(plan, disc, [Delivered((11.0, 5.0, 300.0), 3.0, 3.0)]).planes[0].figures
    assert 1.0 < off1["fnr_percent"] < 30.0 and off1["centroid_deviation_mm"] == pytest.approx(1.0, abs=0.05)


def test_evaluation_of_the_simulated_lesion_meets_the_goals(contours, tmp_path):
    plan = make_plan(contours, PlanParams())
    ev = evaluate(plan, contours)
    t = ev.totals
    assert t["fnr_percent"] <= 5.0 and t["completion_percent"] >= 95.0
    assert t["centroid_deviation_mm_max"] <= 1.0
    # a spot whose power was cut short does not count
    partial = [Delivered(s.focus_mm, s.duration_s if i % 2 else 0.5, s.duration_s) for i, s in enumerate(plan.spots)]
    worse = evaluate(plan, contours, partial).totals
    assert worse["spots_delivered"] == len(plan.spots) // 2 and worse["fnr_percent"] > 20.0
    figure(ev, tmp_path / "fig.png")
    assert (tmp_path / "fig.png").stat().st_size > 10_000


def test_cli_plan_make_and_evaluate(contours, tmp_path, niuts):
    seg = {
        "format": "niuts-segmentation",
        "version": 1,
        "slices": [{"index": k, "contour_mm": c.tolist()} for k, c in contours.items()],
    }
    (tmp_path / "seg.json").write_text(json.dumps(seg))
    r = niuts("plan", "make", "--segmentation", tmp_path / "seg.json", "--out", tmp_path / "plan.toml")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["spots"] >= 10
    cmd = ["plan", "evaluate", "--segmentation", tmp_path / "seg.json", "--plan", tmp_path / "plan.toml"]
    r = niuts(*cmd, "--figure", tmp_path / "f.png")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["total"]["fnr_percent"] <= 5.0 and (tmp_path / "f.png").exists()
    bad = niuts(
        "plan", "make", "--segmentation", tmp_path / "seg.json", "--out", tmp_path / "x.toml", "--plane-z", "200"
    )
    assert bad.returncode == 2 and "unreachable" in bad.stderr and "spot 0" in bad.stderr


def test_a_tall_lesion_gets_planes_deepest_first_and_phi_turns_the_mechanism():
    # 24 mm high: three 10 mm layers (planes at the middle of each), far from the transducer first
    contours = {k: _circle((20.0, 0.0), 3.0, 290.0 + k) for k in range(0, 25)}
    plan = make_plan(contours, PlanParams(phi_deg=15.0))
    assert plan.planes_z_mm == pytest.approx((294.0, 302.0, 310.0))
    zs = [s.focus_mm[2] for s in plan.spots]
    assert zs == sorted(zs, reverse=True)  # the beam points up (+z): the top plane is the deepest
    for s in plan.spots:
        m = KIN.forward(np.asarray(s.joints))  # base <- end effector: the focus, J1 turned by phi
        assert np.allclose(m[:3, 3], s.focus_mm, atol=1e-6)
        assert np.allclose(m[:3, 2], s.beam, atol=1e-9)
        assert s.joints[0] == pytest.approx(15.0)
