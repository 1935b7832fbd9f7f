#!/usr/bin/env python3
"""Fault-free intervals: `niuts sim room` and `niuts run` side by side, nothing injected.

The room and the daemon run as processes (``bench/treatment.py``'s :class:`Case`) on
``--config`` (default: ``config.toml``, 30 frames/s, two planes, the 10 ms cycle budget),
tracking and following on their own (``auto_track``, ``auto_follow``), for ``--seconds``;
nothing is fired and no fault is injected. A fault the daemon latches is acknowledged at
once, as an operator would, so each one counts. From the daemon's log: the faults latched
per minute by kind, and for every cycle over its budget (``late_cycle``) the stage that took
longest, with the median of each stage over the late cycles; the load average before and
after (the machine is shared: say what else ran).

    python bench/intervals.py --seconds 120 --json bench/results/intervals.json
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import json
import os
import shutil
import sys
import time
from datetime import datetime
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder and import the treatment bench by path
HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
REPO = HERE.parent

import numpy as np  # noqa: E402

from niuts_daemon.stats import write_json  # noqa: E402

_spec = importlib.util.spec_from_file_location("treatment", HERE / "treatment.py")
treatment = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(treatment)


def profile(log_path: Path, t0_wall: float) -> dict:
    """Faults by kind and the late cycles' stages from the daemon's JSON log (after ``t0_wall``, epoch s)."""
    faults: collections.Counter[str] = collections.Counter()
    longest: collections.Counter[str] = collections.Counter()
    stages: dict[str, list[float]] = collections.defaultdict(list)
    late = 0
    for line in log_path.read_text().splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        ts = e.get("timestamp")
        if ts is None or datetime.fromisoformat(ts.replace("Z", "+00:00")).timestamp() < t0_wall - 1:
            continue
        if e.get("event") == "fault_latched":
            faults[e["fault"]] += 1
        elif e.get("event") == "late_cycle":
            late += 1
            st = {k: v for k, v in e["stage_ms"].items() if k != "acquire"}  # acquire: the frame's age, not work
            longest[max(st, key=st.get)] += 1
            for k, v in e["stage_ms"].items():
                stages[k].append(v)
    return {
        "faults": dict(faults.most_common()),
        "late_cycles": late,
        "late_cycle_longest_stage": dict(longest.most_common()),
        "late_cycle_stage_median_ms": {k: float(np.median(v)) for k, v in stages.items()},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the room and the daemon, acknowledge what latches, print and write the profile."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="how long to run after both are up, s")
    ap.add_argument("--config", default=str(REPO / "config.toml"), help="the room's configuration")
    ap.add_argument("--dir", default="/tmp/niuts-intervals", help="work folder (the room's and the daemon's logs)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error("--seconds must be positive")
    work = Path(args.dir)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    load0 = os.getloadavg()
    case = treatment.Case(work, Path(args.config))
    try:
        t0_wall, t0 = time.time(), time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            if case.status()["faults"]:
                case.call("acknowledge")
            time.sleep(0.5)
        minutes = (time.monotonic() - t0) / 60.0
    finally:
        case.close()
    res = profile(work / "daemon.log", t0_wall)
    n = sum(res["faults"].values())
    res.update(
        seconds=minutes * 60.0,
        faults_per_min=n / minutes,
        faults_per_min_by_kind={k: v / minutes for k, v in res["faults"].items()},
        loadavg_before=list(load0),
        loadavg_after=list(os.getloadavg()),
        config=args.config,
    )
    print(f"{minutes * 60:.0f} s, load {load0[0]:.2f} -> {res['loadavg_after'][0]:.2f}: {n / minutes:.1f} faults/min")
    for k, v in res["faults_per_min_by_kind"].items():
        print(f"  {k:<20} {v:6.2f} / min")
    print(f"late cycles: {res['late_cycles']}; longest stage: {res['late_cycle_longest_stage']}")
    print(
        "  median over late cycles, ms: "
        + ", ".join(f"{k} {v:.2f}" for k, v in res["late_cycle_stage_median_ms"].items())
    )
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
