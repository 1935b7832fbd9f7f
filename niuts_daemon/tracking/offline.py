"""Offline tools on recordings: build a template, track a recording into a CSV, plot it.

    niuts template build --video PREOP --roi X,Y,W,H [--method robust|plain] --out T.npz
    niuts track --video LIVE --template T.npz --out TRAJ.csv [--plot OUT.png]

TRAJ.csv: ``frame,t_s,x_px,y_px,score,state``, one row per frame of LIVE; ``x_px, y_px`` the
sub-pixel top-left corner of the template (the ROI's convention), empty when the target is not
trusted; ``state`` tracking, lost or reacquiring. The first frame of LIVE is searched whole;
the position is trusted after ``reacquire_frames`` consistent frames.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from drivers.imaging.recording import open_recording
from niuts_daemon.tracking import template as tmpl
from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams, TrackOutput


def read_all(path: str | Path, fps: float = 30.0) -> tuple[list[np.ndarray], np.ndarray]:
    """Every frame of a recording, with its times (s); ``fps`` only for frame folders."""
    frames, ts = [], []
    for _, t, img in open_recording(path, fps=fps).frames():
        frames.append(img)
        ts.append(t)
    return frames, np.asarray(ts)


def build_template(video: str | Path, roi, method: str = "robust", fps: float = 30.0) -> tmpl.Template:
    frames, ts = read_all(video, fps)
    return tmpl.build(frames, ts, tuple(roi), tmpl.BuildParams(method=method))


def tracker_for(t: tmpl.Template, params: TrackerParams | None = None) -> PlaneTracker:
    p = params or TrackerParams(predict=t.method == "robust")
    fs = t.params.get("fps")
    mask = None if t.method == "plain" else t.mask
    return PlaneTracker(t.image, mask, p, t.ml_xy if p.predict else None, fs, entries=t.entries())


def track_frames(tr: PlaneTracker, frames, ts) -> list[TrackOutput]:
    """Track every frame. The first is searched whole, and like any re-acquisition it is
    trusted only after ``reacquire_frames`` consistent matches: a first-frame look-alike must
    not start a treatment on the wrong structure."""
    return [tr.step(img, t) for img, t in zip(frames, ts)]


def write_csv(path: str | Path, ts, outs: list[TrackOutput]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "t_s", "x_px", "y_px", "score", "state"])
        for i, (t, o) in enumerate(zip(ts, outs)):
            x, y = (f"{o.pos[0]:.4f}", f"{o.pos[1]:.4f}") if o.pos is not None else ("", "")
            w.writerow([i, f"{t:.6f}", x, y, f"{o.score:.5f}", o.state])


def plot(path: str | Path, ts, outs: list[TrackOutput], title: str = "") -> None:
    """Trajectory (x, y) and correlation over time, like the paper's figures 4 and 8."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("niuts: --plot needs matplotlib: pip install 'niuts[plot]'") from None
    xs = np.array([o.pos[0] if o.pos else np.nan for o in outs])
    ys = np.array([o.pos[1] if o.pos else np.nan for o in outs])
    sc = np.array([o.score for o in outs])
    lost = np.array([o.state != "tracking" for o in outs])
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    a.plot(ts, xs, label="x (px)")
    a.plot(ts, ys, label="y (px)")
    a.set_ylabel("template position (px)")
    a.legend(loc="upper right")
    a.set_title(title)
    b.plot(ts, sc, color="k", lw=0.8)
    b.fill_between(ts, 0, 1, where=lost, color="r", alpha=0.2, transform=b.get_xaxis_transform(), label="not tracking")
    b.set_ylabel("correlation")
    b.set_xlabel("time (s)")
    b.set_ylim(-0.2, 1.0)
    b.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
