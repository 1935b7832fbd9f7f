#!/usr/bin/env python3
"""Tracking on more than one world: refusals, misses and the largest trusted error per set, and speed.

1. Scoring sets (bench/worlds/): the project's own simulator (two scenarios) and a second
   simulator on a different image model (point scatterers convolved with a point-spread
   function, irregular breathing, drift, a stone with its shadow, a rib, bubbles, contact loss).
   Each: a pre-operative recording to build on and a live one to track, static probe; ROIs
   drawn systematically (an R2 sequence) on tissue that stays in the image, ``--templates``
   small (24-40 px) and ``--large`` large (56-80 px). Per method (plain: T_org, eq. 1-3;
   robust+bank: the masked template, phase bank and prediction): refused ROIs, the miss rate
   counting a refused ROI's frames as missed (a miss: no trusted position, or one more than
   1.5 mm off), mean and p95 error of trusted positions, and the LARGEST TRUSTED ERROR.
2. Real wire recordings from PLUS (bench/worlds/plus_wires.py): every wire echo tracked, and
   followed against the stepper's encoder next to a brightness-centroid reference.
3. Speed: masked 64x64 template in a +-40 px window, and a full-frame re-acquisition on
   640x480, each beside OpenCV's masked ``matchTemplate`` on the same images.

    python bench/tracking.py --json bench/results/tracking.json
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs; the scoring
# worlds are imported from bench/worlds/ (module names that shadow nothing)
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent / "worlds"))

import cv2
import numpy as np
import plus_wires
import scoring
import sim_sets

from niuts_daemon.stats import summarize, write_json
from niuts_daemon.tracking import template as tm
from niuts_daemon.tracking.ncc import PreparedTemplate, peak, refine
from niuts_daemon.tracking.offline import track_frames, tracker_for
from niuts_daemon.tracking.robust import PlaneTracker

METHODS = ("plain", "robust+bank")
SETS = (*sim_sets.OWN, *sim_sets.PSF)


def evaluate(s: scoring.ScoringSet, n_small: int, n_large: int) -> dict:
    """Every method on every ROI of the set; figures per size class, and the ROIs behind the worst."""
    res: dict = {
        "what": s.what,
        "mm_per_px": s.mm_per_px,
        "live_frames": len(s.live),
        "refusals": [],
        "worst": {},
        "per_roi": [],
    }
    for size_class, n, sizes in (("small", n_small, scoring.SMALL), ("large", n_large, scoring.LARGE)):
        errs: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
        refused = {m: 0 for m in METHODS}
        gates: dict[str, collections.Counter] = {m: collections.Counter() for m in METHODS}
        for roi in scoring.draw_rois(s, n, sizes):
            truth = s.truth(roi)
            for m in METHODS:
                try:
                    t = tm.build(s.pre, s.t_pre, roi, tm.BuildParams(method="plain" if m == "plain" else "robust"))
                except tm.TemplateError as exc:
                    refused[m] += 1
                    res["refusals"].append({"roi": list(roi), "method": m, "why": str(exc)})
                    continue
                outs = track_frames(tracker_for(t), s.live, s.t_live)
                e = np.array(
                    [
                        np.inf if o.pos is None else float(np.hypot(*(np.asarray(o.pos) - truth[i]))) * s.mm_per_px
                        for i, o in enumerate(outs)
                    ]
                )
                errs[m].append(e)
                fin = e[np.isfinite(e)]
                why = collections.Counter(o.why for o in outs if o.why)
                gates[m].update(why)
                res["per_roi"].append(
                    {
                        "roi": list(roi),
                        "method": m,
                        "miss_pct": float(100 * np.mean(e > 1.5)),
                        "max_mm": float(fin.max()) if fin.size else None,
                        "untrusted_why": dict(why.most_common(4)),
                        "warnings": t.diagnostics.get("warnings", []),
                    }
                )
                w = res["worst"].setdefault(m, {"largest_trusted_error_mm": 0.0})
                if fin.size and fin.max() > w["largest_trusted_error_mm"]:
                    res["worst"][m] = {
                        "largest_trusted_error_mm": float(fin.max()),
                        "roi": list(roi),
                        "size": size_class,
                    }
        for m in METHODS:
            res.setdefault(m, {})[size_class] = scoring.score(errs[m], refused[m], len(s.live))
            # which gate distrusted how many frames (of built ROIs): what the miss rate is made of
            res[m][size_class]["untrusted_why"] = dict(gates[m].most_common())
    return res


def speed(rng: np.random.Generator, reps: int) -> dict:
    """Matching time, ours beside OpenCV's masked matchTemplate, and whether the positions agree."""
    frames = sim_sets.own_set("own_breath15_nf1-3", 20.0, 2.0, 0.0).pre
    big = [cv2.resize(f, (640, 480)) for f in frames]
    tpl = frames[0][118:182, 168:232].copy()
    mask = (rng.random((64, 64)) > 0.25).astype(np.uint8)
    out = {}
    # +-40 px window around the template
    region_of = lambda f: f[78 : 78 + 144, 128 : 128 + 144]  # noqa: E731
    prep = PreparedTemplate(tpl, mask, (144, 144))
    ours, ocv, same, fine = [], [], 0, []
    for k in range(reps):
        r = region_of(frames[k % len(frames)])
        t0 = time.perf_counter()
        x, y, _ = peak(prep.scores(r))
        ours.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        refine(r, tpl, mask, x, y)  # the robust tracker's sub-pixel step after the peak
        fine.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        s = cv2.matchTemplate(r, tpl, cv2.TM_CCOEFF_NORMED, mask=mask)
        s[~np.isfinite(s)] = -1
        _, _, _, loc = cv2.minMaxLoc(s)
        ocv.append((time.perf_counter() - t0) * 1e3)
        same += (round(x), round(y)) == loc
    out["window_masked_64"] = {
        "ours_ms": summarize(ours),
        "opencv_ms": summarize(ocv),
        "same_position_pct": 100 * same / reps,
        "refine_ms": summarize(fine),
    }
    btpl = big[0][236:300, 288:352].copy()
    tr = PlaneTracker(btpl, mask)
    ours, ocv, same = [], [], 0
    n = max(10, reps // 10)
    for k in range(n):
        f = big[k % len(big)]
        t0 = time.perf_counter()
        x, y, _ = tr.search_frame(f)
        ours.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        s = cv2.matchTemplate(f, btpl, cv2.TM_CCOEFF_NORMED, mask=mask)
        s[~np.isfinite(s)] = -1
        _, _, _, loc = cv2.minMaxLoc(s)
        ocv.append((time.perf_counter() - t0) * 1e3)
        same += abs(round(x) - loc[0]) <= 0 and abs(round(y) - loc[1]) <= 0
    out["full_frame_masked_64_640x480"] = {
        "ours_ms": summarize(ours),
        "opencv_ms": summarize(ocv),
        "same_position_pct": 100 * same / n,
    }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--templates", type=int, default=24, help="small ROIs (24-40 px) per set")
    ap.add_argument("--large", type=int, default=8, help="large ROIs (56-80 px) per set")
    ap.add_argument("--sets", default=",".join(SETS), help=f"comma-separated, of: {', '.join(SETS)}")
    ap.add_argument("--fps", type=float, default=15.0, help="frame rate of the simulated recordings")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each pre-operative recording, s")
    ap.add_argument("--live-seconds", type=float, default=30.0, help="length of each live recording, s")
    ap.add_argument("--reps", type=int, default=300, help="repetitions of the speed measurement")
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--no-wires", action="store_true")
    ap.add_argument(
        "--renderer",
        choices=("scatterers", "speckle-field"),
        default=None,
        help="the project's simulator's [sim] renderer for its sets (default: config.toml's)",
    )
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rng = np.random.default_rng(2026)
    res: dict = {"sets": {}, "settings": vars(args)}
    for name in [n for n in args.sets.split(",") if n]:
        if name not in SETS:
            ap.error(f"--sets: unknown set {name!r} (one of {', '.join(SETS)})")
        t0 = time.perf_counter()
        if name in sim_sets.OWN:
            world = sim_sets.own_set(name, args.fps, args.seconds, args.live_seconds, args.renderer)
        else:
            world = sim_sets.psf_set(name, args.fps, args.seconds, args.live_seconds)
        r = res["sets"][name] = evaluate(world, args.templates, args.large)
        print(f"set {name} ({time.perf_counter() - t0:.0f} s): {r['what']}")
        print(
            f"  {'method':<13}{'size':<7}{'ROIs':>5}{'refused':>8}{'miss %':>8}{'mean mm':>9}{'p95 mm':>8}{'max mm':>8}{'>2.5mm':>8}"
        )
        for m in METHODS:
            for size_class, v in r[m].items():
                if not v.get("rois"):
                    continue
                f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
                print(
                    f"  {m:<13}{size_class:<7}{v['rois']:>5}{v['refused']:>8}{v['miss_rate_pct']:>8.2f}{f(v['mean_mm']):>9}"
                    f"{f(v['p95_mm']):>8}{f(v['largest_trusted_error_mm']):>8}{v['trusted_over_2_5mm']:>8}"
                )
                if v.get("untrusted_why"):
                    print(
                        "    untrusted frames by gate: " + ", ".join(f"{k} {n}" for k, n in v["untrusted_why"].items())
                    )
    if not args.no_wires:
        res["wires"] = plus_wires.evaluate_all()
        for name, w in res["wires"].items():
            print(plus_wires.describe(name, w))
    if not args.no_speed:
        res["speed"] = speed(rng, args.reps)
        for k, v in res["speed"].items():
            print(
                f"speed {k}: ours {v['ours_ms']['median']:.3f} / {v['ours_ms']['p99']:.3f} ms, OpenCV "
                f"{v['opencv_ms']['median']:.3f} / {v['opencv_ms']['p99']:.3f} ms (median / p99), "
                f"same position {v['same_position_pct']:.0f} %"
            )
            if "refine_ms" in v:
                print(
                    f"  then the ECC sub-pixel refinement: {v['refine_ms']['median']:.3f} / {v['refine_ms']['p99']:.3f} ms"
                )
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
