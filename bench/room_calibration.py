#!/usr/bin/env python3
"""The simulated room's calibration against the room's own true chain.

For each seed the room's true chain is drawn a few mm and degrees off the typed-in one
(``[sim.chain_error]``: probe_to_ee up to 3 mm and 2 deg per axis, each plane's image_to_probe
up to 1 mm and 1 deg), the room records its N-wire session (``niuts sim nwire-scan``'s code:
40 calibration and 20 validation frames per plane, 20 hand-eye poses, tracker noise ``s`` mm
per axis and ``s`` deg for each ``s`` in ``--noise``), and the daemon's calibration code
(``niuts calibrate probe``, ``hand-eye``, the chain file's rigid split) calibrates it. Reported,
per plane, over the seeds: where the calibrated chain puts the ROI centre (the tracked target's
pixel) against where the room's true chain puts it (mm; median and max), the largest such
difference over the image's corners (mm), the rotation difference of image-to-end-effector
(deg), the N-wire validation 3-D error, and the typed-in chain's error at the ROI centre.

    python bench/room_calibration.py --json bench/results/room_calibration.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np

from niuts_daemon.calibration import handeye
from niuts_daemon.calibration.chain import split_scale
from niuts_daemon.calibration.fcal import calibrate_probe
from niuts_daemon.config import Config, load_config
from niuts_daemon.stats import write_json
from simroom.nwire import NWireScan, ScanSettings
from simroom.truth import image_to_ee

REPO = Path(__file__).resolve().parents[1]


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    return handeye.rotation_angle_deg(a[:3, :3].T @ b[:3, :3])


def one_run(base: Config, seed: int, noise: float, workdir: Path) -> list[dict]:
    """One room with a random true chain, its session calibrated; per plane, the differences."""
    rng = np.random.default_rng(seed)
    d = base.model_dump()
    d["sim"]["chain_error"] = {
        "probe_to_ee_mm": rng.uniform(-3, 3, 3).tolist(),
        "probe_to_ee_deg": rng.uniform(-2, 2, 3).tolist(),
        "image_to_probe_mm": rng.uniform(-1, 1, 3).tolist(),
        "image_to_probe_deg": rng.uniform(-1, 1, 3).tolist(),
    }
    cfg = Config.model_validate(d)
    paths = NWireScan(cfg, ScanSettings(noise_mm=noise, noise_deg=noise, seed=seed)).write(workdir)
    poses = json.loads(Path(paths["hand_eye"]).read_text())
    he = handeye.solve_registered(
        np.array(poses["ee_to_base"]), np.array(poses["marker_to_tracker"]), np.array(poses["tracker_to_base"])
    )
    rows = []
    for i, p in enumerate(cfg.imaging.planes):
        res = calibrate_probe(paths[f"{p.name}.calibration"], paths[f"{p.name}.validation"], paths[f"{p.name}.phantom"])
        rigid, sp, _ = split_scale(res.image_to_probe, p.width_px, p.height_px)
        calibrated = he.marker_to_ee @ rigid @ np.diag([sp[0], sp[1], 1.0, 1.0])  # px -> ee
        true = image_to_ee(cfg, i) @ np.diag([p.spacing_mm[0], p.spacing_mm[1], 1.0, 1.0])
        typed = (
            np.array(cfg.imaging.probe_to_ee)
            @ np.array(p.image_to_probe)
            @ np.diag([p.spacing_mm[0], p.spacing_mm[1], 1.0, 1.0])
        )
        x, y, w, h = p.roi_px
        roi = np.array([x + (w - 1) / 2, y + (h - 1) / 2, 0.0, 1.0])
        corners = [np.array([u, v, 0.0, 1.0]) for u in (0, p.width_px) for v in (0, p.height_px)]
        rows.append(
            {
                "seed": seed,
                "noise": noise,
                "plane": p.name,
                "roi_centre_mm": float(np.linalg.norm((calibrated - true) @ roi)),
                "corners_max_mm": max(float(np.linalg.norm((calibrated - true) @ c)) for c in corners),
                "rotation_deg": _rotation_deg(he.marker_to_ee @ rigid, image_to_ee(cfg, i)),
                "validation_3d_mm": float(res.report()["validation_3d_mm"]["mean"]),
                "typed_in_roi_centre_mm": float(np.linalg.norm((typed - true) @ roi)),
            }
        )
    return rows


def main() -> int:
    """Run the seeds at each noise level, print the table, write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO / "examples" / "sim-room.toml"), help="the room's configuration")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--noise", default="0.05,0.1,0.2", help="tracker noise levels, mm per axis and deg (sd)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    base = load_config(args.config)
    rows: list[dict] = []
    t0 = time.perf_counter()
    for noise in (float(s) for s in args.noise.split(",")):
        for seed in range(args.seeds):
            with tempfile.TemporaryDirectory() as tmp:
                rows += one_run(base, seed, noise, Path(tmp))
    seconds = time.perf_counter() - t0
    summary = []
    print(f"{args.seeds} rooms per noise level, {seconds:.0f} s")
    print("| noise | plane | ROI centre median mm | ROI centre max mm | corners max mm | rotation max deg |")
    print("| ---: | --- | ---: | ---: | ---: | ---: |")
    for noise in sorted({r["noise"] for r in rows}):
        for plane in dict.fromkeys(r["plane"] for r in rows):
            rs = [r for r in rows if r["noise"] == noise and r["plane"] == plane]
            s = {
                "noise": noise,
                "plane": plane,
                "roi_centre_mm_median": float(np.median([r["roi_centre_mm"] for r in rs])),
                "roi_centre_mm_max": max(r["roi_centre_mm"] for r in rs),
                "corners_max_mm": max(r["corners_max_mm"] for r in rs),
                "rotation_deg_max": max(r["rotation_deg"] for r in rs),
                "validation_3d_mm_median": float(np.median([r["validation_3d_mm"] for r in rs])),
                "typed_in_roi_centre_mm_median": float(np.median([r["typed_in_roi_centre_mm"] for r in rs])),
            }
            summary.append(s)
            print(
                f"| {noise:g} | {plane} | {s['roi_centre_mm_median']:.3f} | {s['roi_centre_mm_max']:.3f} | "
                f"{s['corners_max_mm']:.3f} | {s['rotation_deg_max']:.3f} |"
            )
    typed = np.median([r["typed_in_roi_centre_mm"] for r in rows])
    print(f"typed-in chain at the ROI centre: median {typed:.2f} mm off the room's true chain")
    if args.json:
        write_json(args.json, {"seconds": seconds, "summary": summary, "runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
