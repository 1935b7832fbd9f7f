#!/usr/bin/env python3
"""Tracking accuracy against ground truth, matching speed, and real wire-phantom data.

1. Simulated sequences (the scatterer phantom, centre plane, static probe as in the paper's
   offline experiments, 0.3 mm/px, 20 fps): a 30 s pre-operative recording and a 30 s live
   recording per scenario; ``--templates`` random small templates (24-40 px) and a few large
   ones (64-96 px). Per method (plain: T_org; robust: masked + prediction; robust+bank: also
   the breathing-phase template bank): mean, p95 and max error of trusted positions (mm) and
   the miss rate (error > 1.5 mm or no position). Templates whose T_org cannot even be tracked
   through the pre-operative recording are refused at build and counted separately.
2. Speed: masked 64x64 template in a +-40 px window, and a full-frame re-acquisition on
   640x480, each side by side with OpenCV's masked ``matchTemplate`` on the same images.
3. Real data: wire echoes in PLUS's USTC_FrameGrabber_TemplateTranslationData.igs.mha tracked
   with the plain template, against the stepper's TemplatePosition (scale fitted, residual mm).

    python bench/tracking.py --json bench/results/tracking.json
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import cv2
import numpy as np

from drivers.imaging.plus import read_sequence
from niuts_daemon.config import parse_config
from niuts_daemon.stats import summarize, write_json
from niuts_daemon.tracking import template as tm
from niuts_daemon.tracking.ncc import PreparedTemplate, peak
from niuts_daemon.tracking.offline import track_frames
from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams
from simroom.room import Room

REPO = Path(__file__).resolve().parents[1]
USTC = REPO.parent / "shared" / "data" / "plus" / "TestImages" / "USTC_FrameGrabber_TemplateTranslationData.igs.mha"
FPS = 20.0
METHODS = ("plain", "robust", "robust+bank")

SCENARIOS = {
    "breath15_nf1-3": dict(breathing_pp_mm=[15.0, 1.5, 6.0], noise=dict(nf1=0.15, nf3=0.3)),
    "breath25_nf1-6": dict(
        breathing_pp_mm=[25.0, 2.0, 8.0],
        breathing_period_s=3.5,
        noise=dict(nf1=0.2, nf3=0.3, nf5=0.2),
        events=[
            dict(factor="nf6", start_s=42.0, duration_s=1.0, level=1.0),
            dict(factor="nf4", start_s=50.0, duration_s=3.0, level=0.7),
        ],
    ),
}


def room_for(scenario: dict, seed: int) -> Room:
    d = tomllib.loads((REPO / "config.toml").read_text())
    sim = d["sim"]
    sim.update({k: v for k, v in scenario.items() if k != "noise"})
    sim["noise"].update(scenario.get("noise", {}))
    sim["seed"] = seed
    return Room(parse_config(d))


def evaluate(room: Room, n_small: int, n_large: int, rng) -> dict:
    pre = [room.render(k / FPS)[1][0] for k in range(int(30 * FPS))]
    tpre = np.arange(len(pre)) / FPS
    live = [room.render(30 + k / FPS)[1][0] for k in range(int(30 * FPS))]
    tlive = 30 + np.arange(len(live)) / FPS
    pose_inv = np.linalg.inv(room.plane_poses()[0])
    per = {m: {"small": [], "large": []} for m in METHODS}
    refused = {"small": 0, "large": 0}
    worst = {m: [] for m in METHODS}
    for size_class, n, lo, hi in (("small", n_small, 24, 41), ("large", n_large, 64, 97)):
        accepted = attempts = 0
        while accepted < n and attempts < 4 * n:  # draw until n templates are accepted
            attempts += 1
            w = int(rng.integers(lo, hi))
            x, y = int(rng.integers(40, 400 - 40 - w)), int(rng.integers(40, 300 - 20 - w))
            centre = room.plane_poses()[0] @ np.array([(x + (w - 1) / 2) * 0.3, (y + (w - 1) / 2) * 0.3, 0, 1])
            truth = []
            for t in tlive:
                p = room.phantom.position(centre[:3], room.breathing.displacement(t))[0]
                u, v, _, _ = pose_inv @ np.append(p, 1.0)
                truth.append((u / 0.3 - (w - 1) / 2, v / 0.3 - (w - 1) / 2))
            truth = np.asarray(truth)
            try:
                robust = tm.build(pre, tpre, (x, y, w, w), tm.BuildParams(method="robust"))
            except tm.TemplateError:
                refused[size_class] += 1
                continue
            accepted += 1
            for m in METHODS:
                if m == "plain":
                    tr = PlaneTracker(robust.image, None, TrackerParams(predict=False))
                elif m == "robust":
                    tr = PlaneTracker(robust.image, robust.mask, TrackerParams(), robust.ml_xy, FPS)
                else:
                    tr = PlaneTracker(
                        robust.image, robust.mask, TrackerParams(), robust.ml_xy, FPS, entries=robust.entries()
                    )
                outs = track_frames(tr, live, tlive)
                err = np.array(
                    [
                        np.inf if o.pos is None else np.hypot(*(np.asarray(o.pos) - truth[i])) * 0.3
                        for i, o in enumerate(outs)
                    ]
                )
                per[m][size_class].append(err)
                fin = err[np.isfinite(err)]
                if fin.size and fin.max() > 2.5:  # name the templates behind a wrong trusted position
                    worst[m].append(
                        {"roi": [x, y, w, w], "trusted_over_2_5mm": int((fin > 2.5).sum()), "max_mm": float(fin.max())}
                    )
    res = {"refused": refused, "wrong_trusted": worst}
    for m in METHODS:
        res[m] = {}
        for size_class in ("small", "large"):
            errs = per[m][size_class]
            if not errs:
                continue
            e = np.concatenate(errs)
            fin = e[np.isfinite(e)]
            res[m][size_class] = {
                "templates": len(errs),
                "frames": int(e.size),
                "miss_rate_pct": float(np.mean(e > 1.5) * 100),
                "mean_mm": float(fin.mean()) if fin.size else None,
                "p95_mm": float(np.percentile(fin, 95)) if fin.size else None,
                "max_mm": float(fin.max()) if fin.size else None,
                "trusted_over_2_5mm": int((fin > 2.5).sum()),
            }
    return res


def speed(rng, reps: int) -> dict:
    room = room_for(SCENARIOS["breath15_nf1-3"], 7)
    frames = [room.render(k / FPS)[1][0] for k in range(40)]
    big = [cv2.resize(f, (640, 480)) for f in frames]
    tpl = frames[0][118:182, 168:232].copy()
    mask = (rng.random((64, 64)) > 0.25).astype(np.uint8)
    out = {}
    # +-40 px window around the template
    region_of = lambda f: f[78 : 78 + 144, 128 : 128 + 144]  # noqa: E731
    prep = PreparedTemplate(tpl, mask, (144, 144))
    ours, ocv, same = [], [], 0
    for k in range(reps):
        r = region_of(frames[k % len(frames)])
        t0 = time.perf_counter()
        x, y, _ = peak(prep.scores(r))
        ours.append((time.perf_counter() - t0) * 1e3)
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


def ustc() -> dict | None:
    if not USTC.exists():
        return None
    seq = read_sequence(USTC)
    pos = seq.values("TemplatePosition")
    spacing = (0.266593, 0.263840)  # USTC_FrameGrabber_StepperCalibrationResultBaseline.xml
    f0 = seq.frames[0]
    # wire echoes: the brightest compact blobs of the first frame
    _, bw = cv2.threshold(cv2.GaussianBlur(f0, (5, 5), 0), float(np.percentile(f0, 99.7)), 255, cv2.THRESH_BINARY)
    n, _, stats, cents = cv2.connectedComponentsWithStats(bw.astype(np.uint8))
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA])[:6] + 1
    wires = []
    for c in order:
        cx, cy = cents[c]
        x, y = int(cx) - 16, int(cy) - 16
        if x < 0 or y < 0 or x + 32 > f0.shape[1] or y + 32 > f0.shape[0]:
            continue
        tpl = f0[y : y + 32, x : x + 32].copy()
        tr = PlaneTracker(
            tpl, None, TrackerParams(predict=False, min_peak_margin=0.0, min_peak_drop=0.0, max_jump_px=20)
        )
        outs = track_frames(tr, list(seq.frames), seq.timestamps - seq.timestamps[0])
        ok = np.array([o.pos is not None for o in outs])
        if ok.sum() < 0.8 * len(outs):
            continue
        xy = np.array([o.pos if o.pos else (np.nan, np.nan) for o in outs])[ok]
        mm = (xy - xy[0]) * np.asarray(spacing)
        p = pos[ok] - pos[ok][0]
        # fit displacement = scale * encoder along the best direction
        A = np.column_stack([p, np.ones_like(p)])
        coef, *_ = np.linalg.lstsq(A, mm, rcond=None)
        resid = mm - A @ coef
        if np.ptp(xy, axis=0).max() < 0.5:  # does not move at all: a screen marker, not a wire echo
            continue
        wires.append(
            {
                "roi": [x, y, 32, 32],
                "scale_mm_per_mm": [float(v) for v in coef[0]],
                "residual_rms_mm": float(np.sqrt((resid**2).sum(axis=1).mean())),
                "residual_max_mm": float(np.sqrt((resid**2).sum(axis=1)).max()),
                "frames": int(ok.sum()),
            }
        )
    # PLUS's own calibration of this stepper: TemplateTranslationAxisOrientation = (-0.0025, 0.0374, 1)
    # in image (x, y, out-of-plane): a parallel wire's echo should move 0.0374 mm in y per mm.
    return {
        "file": USTC.name,
        "encoder_range_mm": float(np.ptp(pos)),
        "wires": wires,
        "plus_translation_axis_xy_per_mm": [-0.00250472, 0.0373949],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--templates", type=int, default=30, help="small templates per scenario")
    ap.add_argument("--large", type=int, default=4, help="large templates per scenario")
    ap.add_argument("--reps", type=int, default=300, help="repetitions of the speed measurement")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rng = np.random.default_rng(2026)
    res = {"scenarios": {}, "speed": speed(rng, args.reps), "ustc": ustc()}
    for i, (name, sc) in enumerate(SCENARIOS.items()):
        res["scenarios"][name] = evaluate(room_for(sc, 11 + i), args.templates, args.large, rng)
        r = res["scenarios"][name]
        print(f"scenario {name}: refused at build {r['refused']}")
        print(f"  {'method':<13}{'size':<7}{'n':>3}{'miss %':>8}{'mean mm':>9}{'p95 mm':>8}{'max mm':>8}{'>2.5mm':>8}")
        for m in METHODS:
            for size_class, s in r[m].items():
                f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
                print(
                    f"  {m:<13}{size_class:<7}{s['templates']:>3}{s['miss_rate_pct']:>8.1f}{f(s['mean_mm']):>9}"
                    f"{f(s['p95_mm']):>8}{f(s['max_mm']):>8}{s['trusted_over_2_5mm']:>8}"
                )
    for k, v in res["speed"].items():
        print(
            f"speed {k}: ours {v['ours_ms']['median']:.3f} / {v['ours_ms']['p99']:.3f} ms, OpenCV "
            f"{v['opencv_ms']['median']:.3f} / {v['opencv_ms']['p99']:.3f} ms (median / p99), "
            f"same position {v['same_position_pct']:.0f} %"
        )
    if res["ustc"]:
        for w in res["ustc"]["wires"]:
            print(
                f"USTC wire at {w['roi'][:2]}: scale ({w['scale_mm_per_mm'][0]:+.4f}, {w['scale_mm_per_mm'][1]:+.4f}) mm/mm, "
                f"residual {w['residual_rms_mm']:.3f} mm RMS, "
                f"{w['residual_max_mm']:.3f} mm max over {w['frames']} frames (encoder range {res['ustc']['encoder_range_mm']:.1f} mm)"
            )
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
