#!/usr/bin/env python3
"""Per-stage and whole-cycle latency of the controller on the simulator.

Runs the service with the given configuration (default: the built-in two-probe, 30 fps
simulator) for ``--minutes`` and prints median, p99 and max of every stage and of the whole
cycle (frame arrival to the end of the device writes), the deadline-miss count and the
frame count. ``acquire`` is the frame's age when its cycle started (capture to arrival).

    python bench/cycle.py --minutes 10 --json bench/out/cycle.json
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np

from niuts_daemon import logs
from niuts_daemon.config import load_config
from niuts_daemon.cycle import STAGES
from niuts_daemon.service import Service
from niuts_daemon.stats import summarize, write_json


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--config", default=None, help="configuration file (default: the built-in simulator)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ap.add_argument(
        "--fifo",
        action="store_true",
        help="run the daemon under SCHED_FIFO (as systemd/niuts.service does; the simulator "
        "processes it starts stay at normal priority); needs root or CAP_SYS_NICE",
    )
    args = ap.parse_args()
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(50))
    cfg = load_config(args.config)
    logs.configure("json", "error")
    # keep plain numbers only: holding every CycleOutcome object would grow the heap and make
    # the garbage collector's full passes stall the loop, measuring the harness, not the daemon
    cap = int(args.minutes * 60 * cfg.service.frame_rate_hz * 1.2) + 100
    rec = np.full((cap, len(STAGES) + 3), np.nan)
    n = [0]

    def keep(o) -> None:
        if n[0] < cap:
            rec[n[0], : len(STAGES)] = [o.stage_ms[s] for s in STAGES]
            rec[n[0], len(STAGES) :] = (o.cycle_ms, o.deadline_met, all(p.trusted for p in o.planes))
            n[0] += 1

    async def run() -> int:
        return await Service(cfg, on_outcome=keep).run(duration=args.minutes * 60)

    try:
        import uvloop

        rc = uvloop.run(run())
        loop_kind = "uvloop"
    except ImportError:
        rc = asyncio.run(run())
        loop_kind = "asyncio"
    r = rec[: n[0]]
    if rc != 0 or not len(r):
        print(f"service exited {rc} after {len(r)} cycles", file=sys.stderr)
        return 1
    k = len(STAGES)
    misses = int((r[:, k + 1] == 0).sum())
    res = {
        "cycle_ms": summarize(r[:, k]),
        "stages_ms": {s: summarize(r[:, i]) for i, s in enumerate(STAGES)},
        "deadline_misses": misses,
        "frames": len(r),
        "planes": len(cfg.imaging.planes),
        "frame_rate_hz": cfg.service.frame_rate_hz,
        "budget_ms": cfg.service.cycle_budget_ms,
        "minutes": args.minutes,
        "tracked_fraction": float(r[:, k + 2].mean()),
        "event_loop": loop_kind,
        "sched_fifo": bool(args.fifo),
        "python": platform.python_version(),
    }
    print(
        f"{len(r)} cycles, {res['planes']} planes at {cfg.service.frame_rate_hz:g} fps, "
        f"{args.minutes:g} min, budget {cfg.service.cycle_budget_ms:g} ms ({loop_kind}{', SCHED_FIFO' if args.fifo else ''})"
    )
    print(f"{'stage':<10}{'median ms':>11}{'p99 ms':>10}{'max ms':>10}")
    for name, s in [*res["stages_ms"].items(), ("cycle", res["cycle_ms"])]:
        print(f"{name:<10}{s['median']:>11.3f}{s['p99']:>10.3f}{s['max']:>10.3f}")
    print(f"deadline misses: {misses}   tracked: {res['tracked_fraction'] * 100:.1f} % of cycles")
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
