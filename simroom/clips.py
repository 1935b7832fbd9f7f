"""Record a simulated sequence: one lossless video per plane plus the ground truth.

    niuts sim record --seconds 30 --out DIR [--fps 20] [--follow none|truth] [--config FILE]

Writes ``DIR/<plane>.mkv`` (FFV1, lossless 8-bit grey; the replay source and ``niuts track``
read it), ``DIR/truth.csv`` with one row per frame and plane (``frame, t_s, plane, u_px,
v_px, elev_mm, x_mm, y_mm, z_mm``: the tracked tissue point in pixels of that plane, its
distance from the plane, and in the base frame) and ``DIR/meta.json`` (frame rate, spacing,
a template ROI centred on the target in the first frame, and the simulation parameters).
``--follow truth`` moves the probes with the target, lagging by ``--lag`` seconds, as a
servo would; ``none`` keeps them still, as in the paper's offline videos.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import cv2
import numpy as np

from niuts_daemon.config import Config
from simroom.room import Room


def target_in_plane(room: Room, plane: int, target_base: np.ndarray) -> tuple[float, float, float]:
    """(u_px, v_px, elevation_mm) of a base-frame point in a plane at the robot's actual pose."""
    pose = room.plane_poses()[plane]
    u_mm, v_mm, e, _ = np.linalg.inv(pose) @ np.append(target_base, 1.0)
    sp = room.cfg.imaging.planes[plane].spacing_mm
    return float(u_mm / sp[0]), float(v_mm / sp[1]), float(e)


def record(
    cfg: Config,
    seconds: float,
    out: Path,
    fps: float | None = None,
    follow: str = "none",
    lag_s: float = 0.1,
    progress=None,
) -> dict:
    """Render ``seconds`` of the simulated patient to ``out``; returns the metadata written."""
    out.mkdir(parents=True, exist_ok=True)
    fps = fps or cfg.service.frame_rate_hz
    room = Room(cfg)
    n = int(round(seconds * fps))
    writers = []
    for p in cfg.imaging.planes:
        path = out / f"{p.name}.mkv"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"FFV1"), fps, (p.width_px, p.height_px), isColor=False)
        if not w.isOpened():
            raise OSError(f"OpenCV cannot write FFV1 video to {path}")
        writers.append(w)
    render_ms = []
    rows = []
    first_px = None
    try:
        for k in range(n):
            t = k / fps
            if follow == "truth":
                lagged = room.target_at(max(0.0, t - lag_s)) - room.target0
                room.actual = room.home + lagged[: len(room.home)]
            t0 = time.perf_counter()
            target, frames = room.render(t)
            render_ms.append((time.perf_counter() - t0) * 1e3 / len(frames))
            for i, (w, img) in enumerate(zip(writers, frames, strict=True)):
                w.write(img)
                u, v, e = target_in_plane(room, i, target)
                rows.append(
                    [
                        k,
                        f"{t:.6f}",
                        cfg.imaging.planes[i].name,
                        f"{u:.4f}",
                        f"{v:.4f}",
                        f"{e:.4f}",
                        *(f"{x:.4f}" for x in target),
                    ]
                )
                if k == 0 and i == 0:
                    first_px = (u, v)
            if progress is not None:
                progress(k + 1, n)
    finally:
        for w in writers:
            w.release()
    with (out / "truth.csv").open("w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["frame", "t_s", "plane", "u_px", "v_px", "elev_mm", "x_mm", "y_mm", "z_mm"])
        wr.writerows(rows)
    p0 = cfg.imaging.planes[0]
    meta = {
        "fps": fps,
        "frames": n,
        "seconds": seconds,
        "follow": follow,
        "lag_s": lag_s if follow == "truth" else None,
        "planes": [
            {
                "name": p.name,
                "file": f"{p.name}.mkv",
                "width_px": p.width_px,
                "height_px": p.height_px,
                "spacing_mm": list(p.spacing_mm),
            }
            for p in cfg.imaging.planes
        ],
        "suggested_roi_px": [int(round(first_px[0] - 32)), int(round(first_px[1] - 32)), 64, 64]
        if first_px
        else list(p0.roi_px),
        "sim": cfg.sim.model_dump(),
        "scatterers": int(len(room.world_phantom().pos)),
        "render_ms_per_frame": {"median": float(np.median(render_ms)), "p99": float(np.percentile(render_ms, 99))},
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta
