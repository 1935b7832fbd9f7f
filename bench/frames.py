#!/usr/bin/env python3
"""Simulator render time per frame, the room's CPU, and frame latency into the controller's cycle.

Per renderer (``--renderers``, ``[sim] renderer``: the scatterer splatting or the speckle field):

1. Render time: the scanner alone, one core (OpenCV single-threaded), every plane, over a
   breathing sequence (``--frames``), the two renderers interleaved frame by frame so that a
   shared machine's load falls on both alike; budget 12 ms per 400x300 frame. The speckle
   field's layers are built first (their time is reported as ``layers_s``).
2. Latency and CPU: the service on the simulator for ``--seconds``; per frame, capture ->
   arrival in the daemon (rendering and transfer), arrival -> cycle start (queueing in the
   daemon), and capture -> cycle start; and the CPU the room's processes (its device process
   and its renderer) and the daemon used, as a fraction of one core.

    python bench/frames.py --json bench/results/frames.json
    python bench/frames.py --renderers speckle-field --seconds 20     # one renderer, short

The top-level ``render_ms`` and ``latency`` are those of the configured renderer;
``by_renderer`` holds every renderer's.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import os
import sys
import time
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import cv2

from niuts_daemon import logs
from niuts_daemon.config import Config, load_config
from niuts_daemon.service import Service
from niuts_daemon.stats import summarize, write_json
from simroom.room import Room, noise_at
from simroom.speckle import SpeckleFieldScanner

# the /proc helpers are the treatment bench's (bench/ is not on sys.path: load them by path)
_spec = importlib.util.spec_from_file_location(
    "treatment_figures", Path(__file__).resolve().parent / "treatment_figures.py"
)
figures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(figures)

RENDERERS = ("scatterers", "speckle-field")


def with_renderer(cfg: Config, renderer: str) -> Config:
    """``cfg`` with ``[sim] renderer`` set."""
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"renderer": renderer})})


def render_times(cfgs: dict[str, Config], n: int) -> dict[str, dict]:
    """Per renderer: per plane the render time's summary (ms), the scatterers, the set-up time."""
    cv2.setNumThreads(1)
    rooms: dict[str, Room] = {}
    out: dict[str, dict] = {}
    for name, cfg in cfgs.items():
        t0 = time.perf_counter()
        rooms[name] = room = Room(cfg)
        t1 = time.perf_counter()
        for sc in room.scanners:
            if isinstance(sc, SpeckleFieldScanner):
                sc.build_all()
        out[name] = {
            "scatterers": int(len(room.world_phantom().pos)),
            "room_s": t1 - t0,
            "layers_s": time.perf_counter() - t1,
        }
    times: dict[tuple[str, int], list[float]] = {
        (name, i): [] for name in rooms for i in range(len(cfg.imaging.planes))
    }
    for k in range(n):
        for name, room in rooms.items():
            cfg = cfgs[name]
            t = k / cfg.service.frame_rate_hz
            d = room.breathing.displacement(t)
            for i, sc in enumerate(room.scanners):
                pose = room.plane_poses()[i]
                t0 = time.perf_counter()
                sc.render(pose, d, t, noise_at(cfg, t), room.target0)
                times[(name, i)].append((time.perf_counter() - t0) * 1e3)
    for (name, i), ts in times.items():
        out[name][cfgs[name].imaging.planes[i].name] = summarize(ts[5:])  # the first frames warm caches
    return out


def descendants_cpu_s() -> float:
    """CPU seconds so far of every process below this one (the room and its renderer)."""
    me = os.getpid()
    ticks = sum(st[1] for pid in figures.process_tree(me) if pid != me and (st := figures.proc_stat(pid)) is not None)
    return ticks / os.sysconf("SC_CLK_TCK")


def latencies(cfg, seconds: float, warmup_s: float) -> dict:
    """Frame latencies over the run, and the CPU of the room and of the daemon after ``warmup_s``."""
    logs.configure("json", "error")
    rows = []
    marks: list[tuple[float, float, float]] = []  # (wall, room CPU s, daemon CPU s)
    t_first: list[float] = []

    def keep(o):
        rows.append(o)
        now = time.monotonic()
        if not t_first:
            t_first.append(now)
        # the CPU window: from warmup_s after the first cycle (the room's start-up is done) to the end
        if (not marks and now - t_first[0] >= warmup_s) or (marks and now - marks[-1][0] >= 1.0):
            marks.append((now, descendants_cpu_s(), time.process_time()))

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
    if len(marks) >= 2:
        wall = marks[-1][0] - marks[0][0]
        room_cpu = (marks[-1][1] - marks[0][1]) / wall
        daemon_cpu = (marks[-1][2] - marks[0][2]) / wall
    else:
        wall = room_cpu = daemon_cpu = float("nan")
    cap_arr = [(r - c) * 1e3 for c, r, _ in frames]
    arr_cyc = [(g - r) * 1e3 for c, r, g in frames]
    cap_cyc = [o.stage_ms["acquire"] for o in rows]
    return {
        "capture_to_arrival_ms": summarize(cap_arr),
        "arrival_to_cycle_ms": summarize(arr_cyc),
        "capture_to_cycle_ms": summarize(cap_cyc),
        "cycles": len(rows),
        "room_cpu_core": room_cpu,
        "daemon_cpu_core": daemon_cpu,
        "cpu_window_s": wall,
        "loadavg": list(os.getloadavg()),
    }


def main() -> int:
    """Run the benchmark, print the figures, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--warmup-s", type=float, default=15.0, help="cycles before the CPU is measured, s")
    ap.add_argument("--config", default=None)
    ap.add_argument(
        "--renderers",
        default=",".join(RENDERERS),
        help=f"comma list of [sim] renderers to compare ({', '.join(RENDERERS)})",
    )
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    names = [r.strip() for r in args.renderers.split(",") if r.strip()]
    bad = [r for r in names if r not in RENDERERS]
    if bad or not names:
        ap.error(f"--renderers: unknown {bad} (known: {', '.join(RENDERERS)})")
    cfg = load_config(args.config)
    cfgs = {name: with_renderer(cfg, name) for name in names}
    renders = render_times(cfgs, args.frames)
    by = {
        name: {"render_ms": renders[name], "latency": latencies(cfgs[name], args.seconds, args.warmup_s)}
        for name in names
    }
    p0 = cfg.imaging.planes[0]
    for name in names:
        r = by[name]["render_ms"]
        print(
            f"{name}: render, one core, {p0.width_px}x{p0.height_px} px, {r['scatterers']} scatterers "
            f"(room {r['room_s']:.1f} s, layers {r['layers_s']:.1f} s):"
        )
        for plane in (p.name for p in cfg.imaging.planes):
            s = r[plane]
            print(f"  {plane:<10} median {s['median']:6.2f} ms   p99 {s['p99']:6.2f} ms   max {s['max']:6.2f} ms")
        lat = by[name]["latency"]
        print(
            f"  over {lat['cycles']} cycles ({args.seconds:g} s, {cfg.service.frame_rate_hz:g} frames/s, "
            f"load {lat['loadavg'][0]:.2f}): room {lat['room_cpu_core'] * 100:.0f} % of a core, "
            f"daemon {lat['daemon_cpu_core'] * 100:.0f} % (over {lat['cpu_window_s']:.0f} s after {args.warmup_s:g} s)"
        )
        for k in ("capture_to_arrival_ms", "arrival_to_cycle_ms", "capture_to_cycle_ms"):
            s = lat[k]
            print(f"  {k:<22} median {s['median']:6.2f}   p99 {s['p99']:6.2f}   max {s['max']:6.2f}")
    main_name = cfg.sim.renderer if cfg.sim.renderer in by else names[0]
    res = {**by[main_name], "renderer": main_name, "by_renderer": by}
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
