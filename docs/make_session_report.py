#!/usr/bin/env python3
"""Render docs/gallery/session_report.png from a real simulated treatment: `niuts sim room`
and `niuts run` as processes, driven through the control socket (template, track, follow,
record, a plan of two spots, a contact loss, a drive fault), then `niuts report`.

    python docs/make_session_report.py [--dir /tmp/niuts-report]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from niuts_daemon.operator.client import Connection  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default="/tmp/niuts-report")
    args = ap.parse_args()
    work = Path(args.dir)
    shutil.rmtree(work, ignore_errors=True)
    room = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "niuts_daemon.cli",
            "sim",
            "room",
            "--dir",
            str(work),
            "--config",
            str(REPO / "examples" / "sim-room.toml"),
        ],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    info = json.loads(room.stdout.readline())
    daemon = subprocess.Popen(
        [sys.executable, "-m", "niuts_daemon.cli", "run", "--config", info["config"]],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=open(work / "daemon.log", "w"),
    )
    try:
        for _ in range(300):
            try:
                c = Connection(info["control_socket"], timeout=120)
                break
            except Exception:
                time.sleep(0.2)

        def ok(cmd, **a):
            r = c.call(cmd, **a)
            if not r["ok"]:
                print(cmd, r["error"]["message"], file=sys.stderr)
            return r

        def fire_until_on(timeout=30):
            t_end = time.monotonic() + timeout
            while time.monotonic() < t_end:
                s = ok("status")["result"]
                if s["power"]["enable"]:
                    return
                if s["faults"]:
                    ok("acknowledge")
                    ok("follow", on=True)
                ok("arm")
                ok("fire")
                time.sleep(0.3)

        def inject(fault, arg):
            room.stdin.write(f"{fault} {arg}\n")
            room.stdin.flush()

        time.sleep(2)
        rid = c.send("template", seconds=20)
        while True:
            r = c.read()
            if r.get("id") == rid and ("done" in r or r.get("ok") is False):
                break
        ok("track", on=True)
        ok("acknowledge")
        ok("follow", on=True)
        time.sleep(3)
        ok("record", on=True)
        ok(
            "plan",
            name="two spots",
            spots=[
                {"offset_mm": [0, 0, 0], "level": 0.6, "dwell_s": 4},
                {"offset_mm": [1.0, 0, 0], "level": 0.6, "dwell_s": 30},
            ],
        )
        fire_until_on()
        time.sleep(6)
        inject("contact_loss", 1.5)
        time.sleep(3)
        fire_until_on()
        time.sleep(4)
        inject("drive_fault", "X")
        time.sleep(2)
        fire_until_on()
        time.sleep(4)
        ok("stop")
        time.sleep(1)
        rec = ok("record", on=False)["result"]["recording"]["file"]
        ok("shutdown")
        daemon.wait(timeout=30)
    finally:
        if daemon.poll() is None:
            daemon.kill()
        room.stdin.write("quit\n")
        room.stdin.flush()
        room.wait(timeout=20)
    out = REPO / "docs" / "gallery" / "session_report.png"
    subprocess.run([sys.executable, "-m", "niuts_daemon.cli", "report", rec, "--out", str(out)], cwd=REPO, check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
