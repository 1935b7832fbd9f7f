#!/usr/bin/env python3
"""Closed-loop visual servo on the simulator: images, tracking, servo, simulated axes.

Runs the whole daemon (``Service``) on the simulated room for ``--seconds`` per case: the
patient breathes (Lujan cos^2n, 15 and 25 mm peak-to-peak along the body axis), both probes
image the target, the tracker finds it, the servo moves the axes (45.2 mm/s, 500 mm/s^2), and
the probes move with them. Per case, with and without prediction (the breathing-pattern
forecast of :mod:`niuts_daemon.tracking.forecast`; for reference the velocity feed-forward; and
none: the goal is the last measured target):

* servo error: |HIFU focus - true target| from the room's ground truth, RMS and max (mm),
  over the cycles after the first ``--settle`` seconds (the pattern needs ~1.5 breaths);
* time speed-limited: the fraction of cycles where the axes' limits held the servo back;
* command-to-motion latency: the lag (ms) that best aligns the commanded focus trajectory with
  the measured one (cross-correlation, sub-cycle by parabolic refinement): setpoint to the
  axis's reported position, including the room's axis report period.

    python bench/servo.py --json bench/results/servo.json
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tomllib
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np

from niuts_daemon import logs
from niuts_daemon.config import parse_config
from niuts_daemon.service import Service
from niuts_daemon.stats import write_json

REPO = Path(__file__).resolve().parents[1]
PREDICTION = ("none", "velocity", "pattern")


def config(pp_mm: float, prediction: str, lead_s: float | None = None, overrides: dict | None = None):
    d = tomllib.loads((REPO / "config.toml").read_text())
    for section, values in (overrides or {}).items():
        d[section].update(values)
    d["sim"]["breathing_pp_mm"] = [pp_mm, pp_mm * 0.1, pp_mm * 0.4]
    d["servo"]["prediction"] = prediction
    if lead_s is not None:
        d["servo"]["lead_s"] = lead_s
    d["log"] = {**d.get("log", {}), "level": "error"}
    return parse_config(d)


def lag_ms(cmd: np.ndarray, meas: np.ndarray, dt: float, max_lag: int = 10) -> float:
    """The delay of meas behind cmd (ms) maximising their correlation (velocity signals)."""
    a, b = np.diff(cmd, axis=0), np.diff(meas, axis=0)
    a = (a - a.mean(0)).ravel()
    scores = []
    for k in range(max_lag + 1):
        x = np.diff(cmd, axis=0)[: len(b) - k]
        y = b[k:]
        x, y = (x - x.mean(0)).ravel(), (y - y.mean(0)).ravel()
        scores.append(float(x @ y / (np.linalg.norm(x) * np.linalg.norm(y) + 1e-12)))
    k = int(np.argmax(scores))
    frac = 0.0
    if 0 < k < max_lag:
        y0, y1, y2 = scores[k - 1], scores[k], scores[k + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den else 0.0
    return (k + frac) * dt * 1e3


def run_case(pp_mm: float, prediction: str, seconds: float, settle: float, overrides: dict | None = None) -> dict:
    cfg = config(pp_mm, prediction, overrides=overrides)
    rows = []

    def keep(o):
        if o.true_error_mm is None or o.estimate is None:
            return
        cmd = o.command.setpoint
        rows.append(
            (
                o.t_start,
                o.true_error_mm,
                bool(o.estimate.trusted),
                bool(o.speed_limited),
                *(o.estimate.focus_mm),
                *(cmd if cmd is not None else [np.nan] * 3),
            )
        )

    rc = asyncio.run(Service(cfg, on_outcome=keep).run(duration=seconds))
    if rc != 0:
        raise SystemExit(f"service exited {rc}")
    r = np.asarray(rows, dtype=float)
    t = r[:, 0] - r[0, 0]
    keep_ = t >= settle
    err = r[keep_, 1]
    focus, cmd = r[keep_, 4:7], r[keep_, 7:10]
    ok = np.all(np.isfinite(cmd), axis=1)
    focus_in_ee = np.asarray(cfg.robot.focus_in_ee_mm)
    dt = cfg.service.frame_period_s
    return {
        "breathing_pp_mm": pp_mm,
        "prediction": prediction,
        "cycles": int(keep_.sum()),
        "rms_mm": float(np.sqrt(np.mean(err**2))),
        "max_mm": float(err.max()),
        "p95_mm": float(np.percentile(err, 95)),
        "trusted_pct": float(r[keep_, 2].mean() * 100),
        "speed_limited_pct": float(r[keep_, 3].mean() * 100),
        "command_to_motion_ms": lag_ms(cmd[ok] + focus_in_ee, focus[ok], dt) if ok.sum() > 20 else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="closed-loop time per case")
    ap.add_argument("--settle", type=float, default=10.0, help="not scored: acquisition and the first breaths")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--predictions", default=",".join(PREDICTION), help="comma list of " + ", ".join(PREDICTION))
    ap.add_argument(
        "--feed-forward", action="store_true", help="servo.feed_forward: the predicted velocity fed forward"
    )
    ap.add_argument("--rate", type=float, help="service.frame_rate_hz (default config.toml's)")
    ap.add_argument("--gain", type=float, help="servo.gain (default config.toml's)")
    args = ap.parse_args()
    logs.configure("json", "error")
    preds = args.predictions.split(",")
    if not set(preds) <= set(PREDICTION):
        ap.error(f"--predictions: each of {PREDICTION} (got {args.predictions!r})")
    over: dict = {"servo": {"feed_forward": args.feed_forward}, "service": {}}
    if args.rate is not None:
        over["service"]["frame_rate_hz"] = args.rate
    if args.gain is not None:
        over["servo"]["gain"] = args.gain
    cases = [run_case(pp, pr, args.seconds + args.settle, args.settle, over) for pp in (15.0, 25.0) for pr in preds]
    print(
        f"{'breathing':>10}{'prediction':>12}{'RMS mm':>9}{'p95 mm':>9}{'max mm':>9}{'trusted %':>11}{'limited %':>11}{'cmd->motion ms':>16}"
    )
    for c in cases:
        lat = "-" if c["command_to_motion_ms"] is None else f"{c['command_to_motion_ms']:.1f}"
        print(
            f"{c['breathing_pp_mm']:>8.0f}mm{c['prediction']:>12}{c['rms_mm']:>9.3f}{c['p95_mm']:>9.3f}"
            f"{c['max_mm']:>9.3f}{c['trusted_pct']:>11.1f}{c['speed_limited_pct']:>11.1f}{lat:>16}"
        )
    if args.json:
        write_json(args.json, {"seconds": args.seconds, "overrides": over, "cases": cases})
    return 0


if __name__ == "__main__":
    sys.exit(main())
