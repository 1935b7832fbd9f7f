#!/usr/bin/env python3
"""How late a simulated device's thread runs beside a busy thread, per interpreter switch interval.

The simulated room's devices (the CiA 402 drives' loops and heartbeats, the slcan bridge, the
SCL drive) are Python threads in the room's process, beside its main thread (the frame loop:
the renderer's pipe, the IMAGE messages, the truth log). A thread that wakes needs the
interpreter lock; the thread that holds it gives it up only after ``sys.getswitchinterval()``
(5 ms by default), and with several threads waiting each can wait several intervals. A
device's 10 ms heartbeat then reaches the daemon 25-29 ms old, and the SCL drive misses its
14.5 ms reply deadline: faults of the simulator, not of the controller.

This measures it without the room: ``--threads`` threads that each wake every ``--period-ms``
and record how late they ran, beside a main thread that serialises JSON (Python work that
holds the lock), for each switch interval. Median, p99, p99.9 and max of the lateness, ms.

    python bench/device_wake.py --json bench/results/device_wake.json
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]  # bench/safety.py shadows `safety`

from niuts_daemon.stats import write_json  # noqa: E402


def measure(switch_s: float, threads: int, period_s: float, seconds: float) -> dict:
    """Lateness (ms) of ``threads`` periodic threads beside a busy main thread at this switch interval."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(switch_s)
    late: list[float] = []
    stop = time.monotonic() + seconds

    def device() -> None:
        due = time.monotonic()
        while True:
            due += period_s
            time.sleep(max(0.0, due - time.monotonic()))
            now = time.monotonic()
            if now >= stop:
                return
            late.append(now - due)

    ts = [threading.Thread(target=device, name=f"bench-device-{k}") for k in range(threads)]
    for t in ts:
        t.start()
    row = {"t": 0.0, "target": [1.0, 2.0, 3.0], "focus": [0.1] * 3, "q": [1.23456] * 5, "level": 0.5}
    work = 0
    try:
        while time.monotonic() < stop:
            for _ in range(100):
                json.dumps(row)
            work += 100
    finally:
        for t in ts:
            t.join()
        sys.setswitchinterval(old)
    a = np.asarray(late) * 1e3
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {
        "switch_interval_ms": switch_s * 1e3,
        "wakes": int(a.size),
        "late_ms": {"median": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(a.max())},
        "main_thread_rows_per_s": work / seconds,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--intervals-ms", default="5,1,0.5", help="switch intervals to measure, ms")
    ap.add_argument("--threads", type=int, default=4, help="periodic device threads")
    ap.add_argument("--period-ms", type=float, default=10.0, help="each device thread's period, ms")
    ap.add_argument("--seconds", type=float, default=3.0, help="per interval")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    rows = [
        measure(float(ms) / 1e3, args.threads, args.period_ms / 1e3, args.seconds)
        for ms in args.intervals_ms.split(",")
    ]
    print(f"{args.threads} threads every {args.period_ms:g} ms beside a busy thread: how late they ran (ms)")
    print("| switch interval ms | wakes | median | p99 | p99.9 | max | busy thread's work / s |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        lt = r["late_ms"]
        print(
            f"| {r['switch_interval_ms']:g} | {r['wakes']} | {lt['median']:.2f} | {lt['p99']:.2f} | "
            f"{lt['p99.9']:.2f} | {lt['max']:.2f} | {r['main_thread_rows_per_s']:.0f} |"
        )
    if args.json:
        write_json(
            args.json,
            {"threads": args.threads, "period_ms": args.period_ms, "seconds": args.seconds, "rows": rows},
        )
        print(json.dumps({"wrote": args.json}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
