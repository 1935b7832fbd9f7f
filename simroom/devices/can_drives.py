"""Simulated CiA 402 drives behind a simulated slcan USB-CAN adapter, as their own process.

    python -m simroom.devices.can_drives --nodes 2,3,4,5 [--counts-per-unit 1500.83]

prints ``{"slcan": "/dev/pts/N", "nodes": [...]}`` on one line, then serves until stdin closes
or SIGTERM/SIGINT. A daemon opens the path with ``interface = "slcan"`` exactly as it opens a
real adapter. Commands on stdin, one per line: ``fault NODE``, ``mute-tpdo NODE``,
``mute-heartbeat NODE``, ``unplug NODE``, ``position NODE`` (prints the drive's position).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading

import can
import canopen

from simroom.devices.cia402_drive import SimCia402Drive
from simroom.devices.slcan_bridge import SlcanBridge


def main(argv: list[str] | None = None) -> int:
    """Run the simulated drives until a signal (``python -m simroom.devices.can_drives``)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nodes", default="2,3,4,5", help="node ids, comma separated")
    ap.add_argument("--counts-per-unit", type=float, default=1500.83)
    args = ap.parse_args(argv)
    nodes = [int(n) for n in args.nodes.split(",") if n]
    channel = f"sim-drives-{os.getpid()}"
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    drives = {n: SimCia402Drive(net, n) for n in nodes}
    adapter_bus = can.Bus(interface="virtual", channel=channel)
    bridge = SlcanBridge(adapter_bus).start()
    for d in drives.values():
        d.start()
    print(json.dumps({"slcan": bridge.path, "nodes": nodes}), flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())

    def commands():
        for line in sys.stdin:
            parts = line.split()
            if len(parts) != 2 or not parts[1].isdigit() or int(parts[1]) not in drives:
                print(json.dumps({"error": f"bad command {line.strip()!r}"}), flush=True)
                continue
            d = drives[int(parts[1])]
            if parts[0] == "fault":
                d.inject_fault()
            elif parts[0] == "mute-tpdo":
                d.tpdo_muted = True
            elif parts[0] == "mute-heartbeat":
                d.mute_heartbeat()
            elif parts[0] == "unplug":
                d.unplug()
            elif parts[0] == "position":
                print(json.dumps({"node": d.node.id, "position": d.position, "state": d.state.value}), flush=True)
            else:
                print(json.dumps({"error": f"unknown command {parts[0]!r}"}), flush=True)
        done.set()

    threading.Thread(target=commands, daemon=True).start()
    done.wait()
    for d in drives.values():
        d.stop()
    bridge.close()
    adapter_bus.shutdown()
    net.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main())
