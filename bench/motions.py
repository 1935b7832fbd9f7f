#!/usr/bin/env python3
"""The robot's motions outside tracking (home, jog, move, rotate) on the simulated room.

Runs the whole daemon (``Service``) on the simulated room with the 5-DOF robot (or
``--model xyz_stage``), DISARMED and not following, and carries out a fixed list of motions
``--repeats`` times through the operations (as the control socket does). Per motion kind:

* planning: the path checked sample by sample and timed (ms, on the event loop);
* planned duration and the time from the start to done (the axes within 0.05 of the goal), s;
* the final error: the largest |joint - goal| the room's axes report at the end;
* the setpoints the cycle sent: the largest joint speed and acceleration between cycles, as a
  fraction of the joint's max_speed and max_accel (below 1: the limits held);
* how many ended otherwise (a fault this machine's load latched; acknowledged, asked again).

The room config is examples/sim-room.toml (15 frames/s) with late_tolerance, the cycle
watchdog's and the stale-frame limits at their maximum: no power is asked for, and on a shared
machine late frames and a descheduled cycle would otherwise latch faults that end the motions
(a fault ending a motion is what the tests check).

    python bench/motions.py --json bench/results/motions.json
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
import tomllib
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np

from niuts_daemon import logs
from niuts_daemon.config import load_config, parse_config
from niuts_daemon.moves import MotionFailed
from niuts_daemon.operations import Refused
from niuts_daemon.robot import five_dof
from niuts_daemon.service import Service
from niuts_daemon.stats import write_json

REPO = Path(__file__).resolve().parents[1]

MOTIONS = {
    "five_dof_parallel": [
        ("move", {"pose": [125.0, 5.0, 3.0, 245.0, 10.0]}),
        ("rotate", {"angle_deg": -20.0, "about": "phi"}),
        ("rotate", {"angle_deg": 5.0, "about": "theta"}),
        ("jog", {"axis": "z", "distance": 8.0}),
        ("jog", {"axis": "J2", "distance": -10.0}),
        ("home", {}),
    ],
    "xyz_stage": [
        ("move", {"pose": [10.0, -5.0, 65.0]}),
        ("jog", {"axis": "y", "distance": 12.0}),
        ("jog", {"axis": "Z", "distance": -4.0}),
        ("home", {}),
    ],
}


def config(model: str):
    """The small machine's room with the chosen robot, not following, late frames only withholding."""
    d = tomllib.loads((REPO / "examples" / "sim-room.toml").read_text())
    if model == "five_dof_parallel":
        r = five_dof.robot()
        d["robot"] = r.model_dump(exclude_none=True)
        d["motion"]["axes"] = [
            {"joint": j.name, "drive": {"backend": "sim"}, "max_status_age_ms": 400.0} for j in r.joints
        ]
    else:
        d["robot"] = load_config(REPO / "config.toml").robot.model_dump(exclude_none=True)
    d["service"].update(
        {
            "auto_follow": False,
            "auto_track": False,
            "late_tolerance": 100,
            "late_window_s": 1.0,
            "watchdog_ms": 1000.0,  # no power is asked for: a descheduled cycle is not what this measures
            "stale_frame_periods": 10.0,
        }
    )
    return parse_config(d)


def _ratios(rows: list[tuple[float, np.ndarray]], vmax: np.ndarray, amax: np.ndarray) -> tuple[float, float]:
    """The largest joint speed and acceleration between the cycles' setpoints, as fractions of the limits."""
    if len(rows) < 3:
        return 0.0, 0.0
    t = np.array([r[0] for r in rows])
    q = np.array([r[1] for r in rows])
    dt = np.diff(t)
    ok = dt > 1e-4
    v = np.diff(q, axis=0)[ok] / dt[ok, None]
    tv = (t[1:][ok] + t[:-1][ok]) / 2
    a = np.diff(v, axis=0) / np.diff(tv)[:, None]
    return float(np.max(np.abs(v) / vmax)), float(np.max(np.abs(a) / amax)) if len(a) else 0.0


async def run(model: str, repeats: int) -> dict:
    """Every motion of the list, ``repeats`` times: the figures per kind."""
    cfg = config(model)
    rows: list[tuple[float, np.ndarray]] = []

    def keep(out) -> None:
        if out.command.setpoint is not None:
            rows.append((out.t_start, np.array(out.command.setpoint, dtype=float)))

    svc = Service(cfg, on_outcome=keep)
    task = asyncio.create_task(svc.run())
    results: dict[str, dict[str, list]] = {}
    retried = 0
    ended_by: dict[str, int] = {}  # what ended the motions that were asked again
    try:
        while svc.cycle.latest is None:
            assert not task.done(), task.result()
            await asyncio.sleep(0.05)
        moves = svc.ops.moves
        for _ in range(repeats):
            for kind, args in MOTIONS[model]:
                key = kind if kind != "rotate" else f"rotate {args['about']}"
                for _attempt in range(6):
                    await svc.ops.acknowledge("bench")
                    try:
                        t0 = time.perf_counter()
                        m = await moves.start(kind, **args)
                        plan_ms = (time.perf_counter() - t0) * 1e3  # the drives' enabling included when inactive
                    except Refused as exc:
                        if "latched" in str(exc):
                            retried += 1
                            await asyncio.sleep(0.2)
                            continue
                        raise
                    rows.clear()
                    t_start = time.monotonic()
                    try:
                        await moves.wait(m)
                    except MotionFailed:
                        retried += 1
                        why = m.why.split(":")[0] if not m.why.startswith("fault latched") else m.why.split(";")[0]
                        ended_by[why] = ended_by.get(why, 0) + 1
                        continue
                    took = time.monotonic() - t_start
                    await asyncio.sleep(0.2)  # the room applies the last setpoint
                    q = np.array([a.actual()[0] for a in svc.axes])
                    v, a = _ratios(rows, moves.vmax, moves.amax)
                    r = results.setdefault(
                        key, {k: [] for k in ("plan_ms", "planned_s", "done_s", "final_error", "v", "a")}
                    )
                    for k, x in zip(
                        r, (plan_ms, m.traj.duration, took, float(np.max(np.abs(q - m.traj.goal))), v, a), strict=True
                    ):
                        r[k].append(x)
                    break
    finally:
        svc.stop_event.set()
        await task
    out = {}
    for key, r in results.items():
        out[key] = {
            "n": len(r["plan_ms"]),
            "plan_ms_median": round(float(np.median(r["plan_ms"])), 3),
            "planned_s": round(float(np.median(r["planned_s"])), 3),
            "done_s_median": round(float(np.median(r["done_s"])), 3),
            "done_s_max": round(float(np.max(r["done_s"])), 3),
            "final_error_max": float(np.max(r["final_error"])),
            "speed_fraction_max": round(float(np.max(r["v"])), 4),
            "accel_fraction_max": round(float(np.max(r["a"])), 4),
        }
    return {
        "model": model,
        "repeats": repeats,
        "frame_rate_hz": cfg.service.frame_rate_hz,
        "retried": retried,
        "ended_by": ended_by,
        "load_average": list(os.getloadavg()),
        "kinds": out,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=sorted(MOTIONS), default="five_dof_parallel")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    logs.configure("json", "error")
    res = asyncio.run(run(args.model, args.repeats))
    print(
        f"{res['model']}, {res['repeats']} repeats, load {res['load_average'][0]:.1f}; {res['retried']} motions "
        f"ended otherwise and asked again: {res['ended_by']}"
    )
    print(
        f"{'motion':<14} {'n':>3} {'plan ms':>8} {'planned s':>10} {'done s (med/max)':>17} {'final err':>10} {'v/vmax':>7} {'a/amax':>7}"
    )
    for key, r in res["kinds"].items():
        print(
            f"{key:<14} {r['n']:>3} {r['plan_ms_median']:>8.2f} {r['planned_s']:>10.3f} "
            f"{r['done_s_median']:>8.3f}/{r['done_s_max']:<8.3f} {r['final_error_max']:>10.2e} "
            f"{r['speed_fraction_max']:>7.3f} {r['accel_fraction_max']:>7.3f}"
        )
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
