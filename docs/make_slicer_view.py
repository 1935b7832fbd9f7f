#!/usr/bin/env python3
"""Render docs/gallery/slicer_view.png from the OpenIGTLink messages the daemon sends to 3D
Slicer: runs the controller on the built-in simulator with ``[streaming]`` on, connects as a
client (pyigtl's codec), takes one complete snapshot (its IMAGEs, TRANSFORMs and STRINGs) and
draws what Slicer's 3-D view shows: both slices placed by their ImageToReference, the probe's
axes, the target and the HIFU focus.

    pip install -e '.[plot]' && python docs/make_slicer_view.py [--out docs/gallery/slicer_view.png]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import sys
from pathlib import Path

import numpy as np
import pyigtl

REPO = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from niuts_daemon import logs  # noqa: E402
from niuts_daemon.config import load_config  # noqa: E402
from niuts_daemon.service import Service  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _snapshot(port: int, skip: int = 30) -> dict:
    """One complete snapshot's messages by device name (after ``skip`` snapshots: tracking settles)."""
    for _ in range(300):
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            break
        except OSError:
            await asyncio.sleep(0.1)
    else:
        raise SystemExit(f"no OpenIGTLink server on port {port}")
    cur: dict = {}
    seen = 0
    try:
        while True:
            head = await reader.readexactly(pyigtl.MessageBase.IGTL_HEADER_SIZE)
            fields = pyigtl.MessageBase.parse_header(head)
            msg = pyigtl.MessageBase.create_message(fields["message_type"])
            msg.unpack(fields, await reader.readexactly(fields["body_size"]))
            cur[msg.device_name] = msg
            if msg.device_name == "Status":
                seen += 1
                if seen > skip and "TargetToReference" in cur:
                    return cur
                cur = {}
    finally:
        writer.close()


def render(msgs: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9, 7), constrained_layout=True)
    ax = fig.add_subplot(projection="3d", computed_zorder=False)  # markers over the slices
    for name, m in msgs.items():
        if not isinstance(m, pyigtl.ImageMessage):
            continue
        img = np.asarray(m.image)[0]
        mat = np.asarray(m.ijk_to_world_matrix, dtype=float)
        step = 4
        jj, ii = np.mgrid[0 : img.shape[0] : step, 0 : img.shape[1] : step]
        pts = mat @ np.stack([ii.ravel(), jj.ravel(), np.zeros(ii.size), np.ones(ii.size)])
        x, y, z = (pts[k].reshape(ii.shape) for k in range(3))
        g = img[::step, ::step] / 255.0
        ax.plot_surface(x, y, z, facecolors=plt.cm.gray(g), rstride=1, cstride=1, shade=False, linewidth=0, zorder=1)
        ax.text(*pts[:3, 0], name, fontsize=8, color="tab:blue")
    probe = np.asarray(msgs["ProbeToReference"].matrix, dtype=float)
    for k, col in enumerate(("tab:red", "tab:green", "tab:blue")):
        ax.quiver(*probe[:3, 3], *(probe[:3, k] * 20.0), color=col, lw=1.5, zorder=5)
    ax.text(*probe[:3, 3], "ProbeToReference", fontsize=8)
    for name, marker, col in (("TargetToReference", "o", "lime"), ("FocusToReference", "x", "red")):
        if name in msgs:
            p = np.asarray(msgs[name].matrix, dtype=float)[:3, 3]
            ax.scatter(*p, marker=marker, s=120, color=col, depthshade=False, label=name, zorder=10, edgecolors="k")
    status = json.loads(msgs["Status"].string)
    corr = ", ".join(f"{k} {v:.3f}" for k, v in status["correlation"].items() if v is not None)
    ax.set_title(
        f"as 3D Slicer receives it: mode {msgs['Mode'].string}, power {msgs['Power'].string}, "
        f"servo error {msgs['ServoErrorMm'].string} mm, correlation {corr}",
        fontsize=9,
    )
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_box_aspect((1, 1, 1))
    ax.legend(loc="upper left", fontsize=8)
    ax.view_init(elev=22, azim=-58)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(REPO / "docs" / "gallery" / "slicer_view.png"))
    args = ap.parse_args()
    logs.configure("json", "error")
    port = _free_port()
    cfg = load_config(None)
    d = cfg.model_dump()
    d["streaming"] = {"enabled": True, "host": "127.0.0.1", "port": port}
    cfg = type(cfg).model_validate(d)
    got: dict = {}

    async def run() -> int:
        svc = Service(cfg)
        task = asyncio.create_task(svc.run(duration=60))
        try:
            got.update(await asyncio.wait_for(_snapshot(port), 50))
        finally:
            svc.stop_event.set()
        return await task

    asyncio.run(run())
    render(got, Path(args.out))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
