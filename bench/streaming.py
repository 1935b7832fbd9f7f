#!/usr/bin/env python3
"""Does a connected 3D Slicer slow the cycle? Cycle time with the live views off, and with the
OpenIGTLink server on, without and with a client (pyigtl, in its own process, taking every
message as Slicer would) in alternating phases of one run, side by side.

    python bench/streaming.py --minutes 4 --json bench/results/streaming.json

Half of ``--minutes`` runs the service with ``[streaming]`` off (the baseline); the other half
runs it with ``[streaming]`` on, the client connecting and disconnecting every ``--phase-s``
seconds. Prints median, p99 and max of the cycle and the deadline misses per condition, and how
many snapshots the client received.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np

from niuts_daemon import logs
from niuts_daemon.config import load_config
from niuts_daemon.service import Service
from niuts_daemon.stats import summarize, write_json

CLIENT = """
import sys, time, pyigtl
c = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=int(sys.argv[1]))
n = 0
t_end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < t_end:
    n += sum(1 for m in c.get_latest_messages() if m.device_name == "Status")
    time.sleep(0.01)
c.stop()
print(n, flush=True)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(cfg, seconds: float, during=None) -> list[tuple[float, float, bool]]:
    """(t_end, cycle_ms, deadline_met) of every cycle of one service run."""
    rows: list[tuple[float, float, bool]] = []

    def keep(o) -> None:
        rows.append((o.t_end, o.cycle_ms, o.deadline_met))

    async def main() -> int:
        svc = Service(cfg, on_outcome=keep)
        task = asyncio.create_task(svc.run(duration=seconds))
        if during is not None:
            while svc.cycle.latest is None and not task.done():
                await asyncio.sleep(0.05)
            await during()
        return await task

    rc = asyncio.run(main())
    if rc != 0:
        raise SystemExit(f"service exited {rc}")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--phase-s", type=float, default=15.0, help="client connected / not connected phases")
    ap.add_argument("--config", default=None)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument(
        "--fifo",
        action="store_true",
        help="the daemon under SCHED_FIFO, as systemd/niuts.service runs it (the views and the client stay at "
        "normal priority); needs root or CAP_SYS_NICE",
    )
    args = ap.parse_args()
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(50))
    logs.configure("json", "error")
    half = args.minutes * 30.0
    base_cfg = load_config(args.config)
    d = base_cfg.model_dump()
    port = _free_port()
    d["streaming"] = {"enabled": True, "host": "127.0.0.1", "port": port}
    on_cfg = type(base_cfg).model_validate(d)

    baseline = _run(base_cfg.model_copy(update={}), half)
    phases: list[tuple[float, float, bool]] = []  # (t0, t1, client connected)
    received = []

    async def alternate() -> None:
        t_end = time.monotonic() + half - 2.0
        connected = False
        while time.monotonic() + args.phase_s < t_end:
            t0 = time.monotonic()
            if connected:
                proc = await asyncio.create_subprocess_exec(
                    sys.executable, "-c", CLIENT, str(port), str(args.phase_s), stdout=subprocess.PIPE
                )
                out, _ = await proc.communicate()
                received.append(int(out.decode().strip() or 0))
            else:
                await asyncio.sleep(args.phase_s)
            phases.append((t0 + 1.0, time.monotonic(), connected))  # 1 s to connect / settle
            connected = not connected

    streaming = _run(on_cfg, half, alternate)
    t = np.array([r[0] for r in streaming])
    ms = np.array([r[1] for r in streaming])
    met = np.array([r[2] for r in streaming])

    def pick(flag: bool):
        m = np.zeros(len(t), dtype=bool)
        for t0, t1, c in phases:
            if c == flag:
                m |= (t >= t0) & (t < t1)
        return m

    res = {}
    for name, vals, ok in (
        ("views off", np.array([r[1] for r in baseline]), np.array([r[2] for r in baseline])),
        ("streaming on, no client", ms[pick(False)], met[pick(False)]),
        ("streaming on, client connected", ms[pick(True)], met[pick(True)]),
    ):
        res[name] = {**summarize(vals), "deadline_misses": int((~ok.astype(bool)).sum())}
    res["client_snapshots_received"] = received
    res["client_phase_s"] = args.phase_s
    res["minutes"] = args.minutes
    res["sched_fifo"] = bool(args.fifo)
    res["load_average"] = os.getloadavg()
    res["python"] = platform.python_version()
    print(f"{'condition':<32}{'cycles':>8}{'median ms':>11}{'p99 ms':>9}{'max ms':>9}{'misses':>8}")
    for name in ("views off", "streaming on, no client", "streaming on, client connected"):
        s = res[name]
        print(f"{name:<32}{s['n']:>8}{s['median']:>11.3f}{s['p99']:>9.3f}{s['max']:>9.3f}{s['deadline_misses']:>8}")
    print(f"client received {sum(received)} snapshots in {len(received)} phases of {args.phase_s:g} s")
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
