#!/usr/bin/env python3
"""Simulator render time per frame, and frame latency into the controller's cycle.

1. Render time: the scanner alone, one core (OpenCV single-threaded), every plane, over a
   breathing sequence (``--frames``); budget 12 ms per 400x300 frame.
2. Latency: the service on the simulator for ``--seconds``; per frame, capture -> arrival in
   the daemon (rendering and transfer), arrival -> cycle start (queueing in the daemon),
   and capture -> cycle start.

    python bench/frames.py --json bench/results/frames.json
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import cv2

from niuts_daemon import logs
from niuts_daemon.config import load_config
from niuts_daemon.service import Service
from niuts_daemon.stats import summarize, write_json
from simroom.room import Room, noise_at


def render_times(cfg, n: int) -> dict:
    cv2.setNumThreads(1)
    room = Room(cfg)
    out = {}
    for i, sc in enumerate(room.scanners):
        ts = []
        for k in range(n):
            t = k / cfg.service.frame_rate_hz
            d = room.breathing.displacement(t)
            pose = room.plane_poses()[i]
            t0 = time.perf_counter()
            sc.render(pose, d, t, noise_at(cfg, t), room.target0)
            ts.append((time.perf_counter() - t0) * 1e3)
        out[cfg.imaging.planes[i].name] = summarize(ts[5:])  # the first frames warm caches
    out["scatterers"] = int(len(room.phantom.pos))
    return out


def latencies(cfg, seconds: float) -> dict:
    logs.configure("json", "error")
    rows = []

    def keep(o):
        rows.append(o)

    svc = Service(cfg, on_outcome=keep)
    frames = []
    orig = [s.next_frame for s in svc.sources]

    for s, nf in zip(svc.sources, orig, strict=True):

        async def wrapped(nf=nf):
            f = await nf()
            frames.append((f.t_capture, f.t_received, time.monotonic()))
            return f

        s.next_frame = wrapped

    asyncio.run(svc.run(duration=seconds))
    cap_arr = [(r - c) * 1e3 for c, r, _ in frames]
    arr_cyc = [(g - r) * 1e3 for c, r, g in frames]
    cap_cyc = [o.stage_ms["acquire"] for o in rows]
    return {
        "capture_to_arrival_ms": summarize(cap_arr),
        "arrival_to_cycle_ms": summarize(arr_cyc),
        "capture_to_cycle_ms": summarize(cap_cyc),
        "cycles": len(rows),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--config", default=None)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    cfg = load_config(args.config)
    res = {"render_ms": render_times(cfg, args.frames), "latency": latencies(cfg, args.seconds)}
    p0 = cfg.imaging.planes[0]
    print(f"render, one core, {p0.width_px}x{p0.height_px} px, {res['render_ms']['scatterers']} scatterers:")
    for name in (p.name for p in cfg.imaging.planes):
        s = res["render_ms"][name]
        print(f"  {name:<10} median {s['median']:6.2f} ms   p99 {s['p99']:6.2f} ms   max {s['max']:6.2f} ms")
    print(f"latency over {res['latency']['cycles']} cycles ({args.seconds:g} s):")
    for k in ("capture_to_arrival_ms", "arrival_to_cycle_ms", "capture_to_cycle_ms"):
        s = res["latency"][k]
        print(f"  {k:<22} median {s['median']:6.2f}   p99 {s['p99']:6.2f}   max {s['max']:6.2f}")
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
