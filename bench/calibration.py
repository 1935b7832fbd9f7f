#!/usr/bin/env python3
"""Calibration figures: PLUS fCal reproduced on its own recordings, and a hand-eye noise sweep.

**Probe (N-wire).** ``niuts calibrate probe``'s code on PLUS's fCal test recordings
(``fCal_Test_Calibration_3NWires`` + ``..._Validation_...``, phantom from
``PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml``), against PLUS's result
(``FreehandCalibration3NWires.results.xml``): the matrix difference (translation mm, rotation
deg), the 3-D errors against PLUS's, and the distance of our dots to PLUS's segmented points.

**Hand-eye.** Simulated robot + tracker poses with a known answer; tracker noise of ``s`` mm
per axis (sd) and ``s`` deg (sd, about a random axis) for each ``s`` in ``--noise``; for each
pose count and every method (OpenCV's five and the joint least-squares refinement), the median
and 95th percentile of the rotation (deg) and translation (mm) error over ``--trials`` runs.

    python bench/calibration.py --json bench/results/calibration.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np

from niuts_daemon.calibration import handeye
from niuts_daemon.calibration.fcal import calibrate_probe
from niuts_daemon.calibration.plus_results import read_plus_results
from niuts_daemon.stats import write_json

REPO = Path(__file__).resolve().parents[1]
PLUS = REPO.parent / "shared" / "data" / "plus"


def _rotation_only(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0))
    return u @ vt


def probe_bench(cal: Path, val: Path, phantom: Path, results: Path) -> dict:
    """Our calibration of PLUS's recordings against PLUS's own result."""
    t0 = time.perf_counter()
    res = calibrate_probe(cal, val, phantom)
    seconds = time.perf_counter() - t0
    rep = res.report()
    ref = read_plus_results(results)
    m = res.image_to_probe
    d_t = float(np.linalg.norm(m[:3, 3] - ref.image_to_probe[:3, 3]))
    d_r = handeye.rotation_angle_deg(_rotation_only(m) @ _rotation_only(ref.image_to_probe).T)
    dists = []
    for obs, ref_pts in ((res.calibration, ref.calibration_points), (res.validation, ref.validation_points)):
        for i, d in zip(obs.frames, obs.dots, strict=True):
            if int(i) in ref_pts:
                dists.extend(np.linalg.norm(d.reshape(-1, 2) - ref_pts[int(i)], axis=1))
    dists = np.array(dists)
    v, c = rep["validation_3d_mm"], rep["calibration_3d_mm"]
    return {
        "seconds": seconds,
        "image_to_probe": rep["image_to_probe"],
        "plus_image_to_probe": ref.image_to_probe.tolist(),
        "translation_difference_mm": d_t,
        "rotation_difference_deg": d_r,
        "pixel_size_mm": rep["pixel_size_mm"],
        "validation_3d_mm": v,
        "calibration_3d_mm": c,
        "plus_validation_3d_mm": list(ref.validation_3d_mm),
        "plus_calibration_3d_mm": list(ref.calibration_3d_mm),
        "validation_mean_vs_plus_percent": 100.0 * (v["mean"] / ref.validation_3d_mm[0] - 1.0),
        "validation_wire_3d_mm": rep["validation_wire_3d_mm"],
        "frames_used": rep["frames_used"],
        "validation_frames_used": rep["validation_frames_used"],
        "frames_with_pose": rep["frames_with_pose"],
        "plus_frames_segmented": [len(ref.calibration_points), len(ref.validation_points)],
        "dots_compared": int(dists.size),
        "dot_distance_to_plus_px": {
            "median": float(np.median(dists)),
            "p95": float(np.percentile(dists, 95)),
            "max": float(dists.max()),
        },
    }


def hand_eye_bench(noises: list[float], pose_counts: list[int], trials: int, seed: int) -> list[dict]:
    """Median / p95 error of every method per noise level and pose count."""
    x = np.eye(4)
    x[:3, :3] = handeye.rotation([1.0, 2.0, 3.0], 0.5)
    x[:3, 3] = [20.0, -35.0, 80.0]
    b = np.eye(4)
    b[:3, :3] = handeye.rotation([0.0, 1.0, 0.2], 2.0)
    b[:3, 3] = [500.0, 100.0, -200.0]
    rng = np.random.default_rng(seed)
    rows = []
    for noise in noises:
        for n in pose_counts:
            errs: dict[str, list[tuple[float, float]]] = {}
            for _ in range(trials):
                b_e, t_p = handeye.simulate(n, rng, x, b, noise, noise)
                for name, r in handeye.solve_all(b_e, t_p).items():
                    errs.setdefault(name, []).append(handeye.pose_error(r.marker_to_ee, x))
            for name, e in errs.items():
                a = np.array(e)
                rows.append(
                    {
                        "noise": noise,
                        "poses": n,
                        "method": name,
                        "rot_deg_median": float(np.median(a[:, 0])),
                        "rot_deg_p95": float(np.percentile(a[:, 0], 95)),
                        "trans_mm_median": float(np.median(a[:, 1])),
                        "trans_mm_p95": float(np.percentile(a[:, 1], 95)),
                    }
                )
    return rows


def main() -> int:
    """Run both parts, print the tables, write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibration", default=str(PLUS / "TestImages" / "fCal_Test_Calibration_3NWires.igs.mha"))
    ap.add_argument("--validation", default=str(PLUS / "TestImages" / "fCal_Test_Validation_3NWires.igs.mha"))
    ap.add_argument(
        "--phantom", default=str(PLUS / "ConfigFiles" / "Testing" / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml")
    )
    ap.add_argument("--plus-results", default=str(PLUS / "TestImages" / "FreehandCalibration3NWires.results.xml"))
    ap.add_argument("--noise", default="0,0.05,0.1,0.2,0.5", help="tracker noise levels, mm and deg (sd)")
    ap.add_argument("--poses", default="10,20,40", help="pose counts")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-probe", action="store_true")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()

    out: dict = {}
    if not args.skip_probe:
        p = probe_bench(Path(args.calibration), Path(args.validation), Path(args.phantom), Path(args.plus_results))
        out["probe"] = p
        v, pv = p["validation_3d_mm"], p["plus_validation_3d_mm"]
        d = p["dot_distance_to_plus_px"]
        print(
            f"probe: {p['frames_used']}/{p['frames_with_pose']['calibration']} calibration and "
            f"{p['validation_frames_used']}/{p['frames_with_pose']['validation']} validation frames segmented "
            f"(PLUS {p['plus_frames_segmented'][0]}/{p['plus_frames_segmented'][1]}), {p['seconds']:.1f} s\n"
            f"  matrix vs PLUS: translation {p['translation_difference_mm']:.2e} mm, rotation {p['rotation_difference_deg']:.2e} deg\n"
            f"  validation 3-D {v['mean']:.4f} +- {v['std']:.4f} mm (PLUS {pv[0]:.4f} +- {pv[1]:.4f}; "
            f"{p['validation_mean_vs_plus_percent']:+.3f} %), calibration {p['calibration_3d_mm']['mean']:.4f} "
            f"+- {p['calibration_3d_mm']['std']:.4f} mm\n"
            f"  dots vs PLUS's ({p['dots_compared']}): median {d['median']:.5f} px, p95 {d['p95']:.5f}, max {d['max']:.5f}"
        )
    noises = [float(s) for s in args.noise.split(",")]
    counts = [int(s) for s in args.poses.split(",")]
    rows = hand_eye_bench(noises, counts, args.trials, args.seed)
    out["hand_eye"] = {"trials": args.trials, "noise_unit": "mm per axis (sd) and deg (sd)", "rows": rows}
    print("\n| noise | poses | method | rot median deg | rot p95 deg | trans median mm | trans p95 mm |")
    print("| ---: | ---: | --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(
            f"| {r['noise']:g} | {r['poses']} | {r['method']} | {r['rot_deg_median']:.3f} | {r['rot_deg_p95']:.3f} | "
            f"{r['trans_mm_median']:.3f} | {r['trans_mm_p95']:.3f} |"
        )
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
