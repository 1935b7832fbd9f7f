#!/usr/bin/env python3
"""Tang's breast workflow: reconstruction against PLUS, segmentation, planning, evaluation.

1. PLUS: SpinePhantomFreehand reconstructed with both PlusLibData device sets, compared with
   PLUS's reference volumes (size, origin, spacing, identical voxels), and the time per
   reconstruction (median of ``--repeat``).
2. Workflow on simulated lesions (``--lesions`` seeds): a robot linear scan -> volume ->
   Livewire from 4 anchors on one slice, propagated -> plan (5.0 mm ablation, 3.5 mm grid,
   1 mm margin) -> evaluation: Dice against the true lesion, FNR (eq. 8) of the planned region
   and of the true lesion section, centroid deviation, overshoot, times.

    python bench/breast.py --json bench/results/breast.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import cv2
import numpy as np

from drivers.imaging.plus import read_sequence
from niuts_daemon.planning.evaluate import evaluate
from niuts_daemon.planning.phantom import Ellipsoid, device_set_xml, dice, linear_scan, voxel_centers
from niuts_daemon.planning.plan import PlanParams, make_plan
from niuts_daemon.planning.segmentation import anchors_to_slices, segment
from niuts_daemon.stats import summarize, write_json
from niuts_daemon.volume.io import Volume, read_volume
from niuts_daemon.volume.plusconfig import read_device_set
from niuts_daemon.volume.reconstruct import TrackedFrame, frames_from_sequence, reconstruct

PLUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "plus"
CASES = {
    "NNLATE": "PlusDeviceSet_VolumeReconstructionOnly_SonixRP_TRUS_D70mm_NN_LATE.xml",
    "LNMAXI": "PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_LN_MAXI.xml",
}


def plus_figures(repeat: int) -> dict:
    frames = frames_from_sequence(read_sequence(PLUS / "TestImages" / "SpinePhantomFreehand.igs.mha"))
    out = {}
    for case, xml in CASES.items():
        ds = read_device_set(PLUS / "ConfigFiles" / "Testing" / xml)
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            res = reconstruct(frames, ds.params, ds.transforms)
            times.append(time.perf_counter() - t0)
        ref = read_volume(PLUS / "TestImages" / f"vtkVolumeReconstructorTest{case}volumeRef.mha")
        g = res.grid
        scanned = (g.data > 0) | (ref.data > 0)
        out[case] = {
            "size": list(g.shape_xyz),
            "ref_size": list(ref.data.shape[::-1]),
            "origin_diff_mm": float(np.abs(g.origin - ref.origin).max()),
            "identical_fraction": float(np.mean(g.data == ref.data)),
            "identical_fraction_scanned": float(np.mean(g.data[scanned] == ref.data[scanned])),
            "seconds": summarize(times),
        }
        print(
            f"{case}: size {out[case]['size']} (ref {out[case]['ref_size']}), identical "
            f"{100 * out[case]['identical_fraction']:.3f} % ({100 * out[case]['identical_fraction_scanned']:.3f} % "
            f"of scanned voxels), {out[case]['seconds']['median']:.2f} s"
        )
    return out


def workflow(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    lesion = Ellipsoid(
        (float(rng.uniform(16, 24)), float(rng.uniform(-4, 0)), 300.0),
        (float(rng.uniform(6, 10)), float(rng.uniform(4.5, 7)), float(rng.uniform(4, 6))),
        float(rng.uniform(-60, 60)),
    )
    t0 = time.perf_counter()
    scan = linear_scan(lesion, (-16.0, 12.0), seed=seed)
    frames = [
        TrackedFrame(f, {("Probe", "Reference"): p}) for f, p in zip(scan.frames, scan.probe_to_base, strict=True)
    ]
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as fh:
        fh.write(device_set_xml(scan))
    ds = read_device_set(fh.name)
    Path(fh.name).unlink()
    res = reconstruct(frames, ds.params, ds.transforms)
    t_vol = time.perf_counter() - t0
    vol = Volume(res.grid.data, res.grid.origin, res.grid.spacing)
    truth = lesion.inside(voxel_centers(vol))
    t0 = time.perf_counter()
    anchored = anchors_to_slices(vol, [lesion.boundary_points(lesion.center[2], 4, float(rng.uniform(0, 90))).tolist()])
    seg = segment(vol, anchored)
    t_seg = time.perf_counter() - t0
    contours = {k: seg.contour_mm(k) for k in seg.contours}
    t0 = time.perf_counter()
    plan = make_plan(contours, PlanParams())
    t_plan = time.perf_counter() - t0
    ev = evaluate(plan, contours)
    # against the truth: the true section on the plane, covered by the spots' circles
    z = plan.planes_z_mm[0]
    res_mm = 0.05
    xs, ys = np.meshgrid(np.arange(0, 40, res_mm), np.arange(-20, 20, res_mm))
    sec = lesion.inside(np.stack([xs, ys, np.full_like(xs, z)], axis=-1))
    treated = np.zeros(xs.shape, np.uint8)
    for s in plan.spots:
        c = (int(round(s.focus_mm[0] / res_mm)), int(round((s.focus_mm[1] + 20) / res_mm)))
        cv2.circle(treated, c, int(round(plan.params.ablation_diameter_mm / 2 / res_mm)), 1, -1)
    tr = treated.astype(bool)
    cy, cx = np.nonzero(tr)
    ty, tx = np.nonzero(sec)
    return {
        "seed": seed,
        "dice_3d": dice(seg.labels() > 0, truth),
        "slices": len(seg.contours),
        "spots": len(plan.spots),
        "fnr_planned_percent": ev.totals["fnr_percent"],
        "fnr_lesion_truth_percent": float(100 * (sec & ~tr).sum() / sec.sum()),
        "centroid_deviation_truth_mm": float(np.hypot(cx.mean() - tx.mean(), cy.mean() - ty.mean()) * res_mm),
        "centroid_deviation_planned_mm": ev.totals["centroid_deviation_mm_max"],
        "overshoot_mm": [ev.planes[0].figures["overshoot_mm_mean"], ev.planes[0].figures["overshoot_mm_std"]],
        "travel_mm": plan.travel_mm,
        "seconds": {"scan_and_volume": t_vol, "segment": t_seg, "plan": t_plan},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--lesions", type=int, default=5)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    figures: dict = {"plus": plus_figures(args.repeat)}
    runs = [workflow(s) for s in range(args.lesions)]
    for r in runs:
        print(
            f"lesion {r['seed']}: Dice {r['dice_3d']:.3f}, {r['spots']} spots, FNR planned {r['fnr_planned_percent']:.2f} %, "
            f"FNR true section {r['fnr_lesion_truth_percent']:.2f} %, centroid {r['centroid_deviation_truth_mm']:.2f} mm, "
            f"overshoot {r['overshoot_mm'][0]:.2f} +- {r['overshoot_mm'][1]:.2f} mm"
        )
    figures["workflow"] = runs
    figures["workflow_summary"] = {
        k: summarize(r[k] for r in runs)
        for k in ("dice_3d", "fnr_planned_percent", "fnr_lesion_truth_percent", "centroid_deviation_truth_mm")
    }
    if args.json:
        write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
