"""Offline tools on recordings: build a template, track a recording into a CSV, plot it.

    niuts template build --video PREOP --roi X,Y,W,H [--method robust|plain] --out T.npz [--json FILE]
    niuts track --video LIVE --template T.npz --out TRAJ.csv [--plot OUT.png]

TRAJ.csv: ``frame,t_s,x_px,y_px,score,state``, one row per frame of LIVE; ``x_px, y_px`` the
sub-pixel top-left corner of the template (the ROI's convention), empty when the target is not
trusted; ``state`` tracking, lost or reacquiring. The first frame of LIVE is searched whole;
the position is trusted after ``reacquire_frames`` consistent frames.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

from niuts_daemon.tracking import template as tmpl
from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams, TrackOutput


def build_template(frames: list[np.ndarray], ts: np.ndarray, roi, method: str = "robust") -> tmpl.BuiltTemplate:
    """Build a template (robust or plain) from a recording's frames and times, ROI in its first frame."""
    return tmpl.build(frames, ts, tuple(roi), tmpl.BuildParams(method=method))


def summary(t: tmpl.BuiltTemplate, out: str | Path) -> str:
    """One line for the terminal, then every warning and skipped check on its own line."""
    d = t.diagnostics
    w, h = t.size
    if t.method == "plain":
        return f"{out}: plain template {w}x{h} (T_org from the first of {d.get('frames', '?')} frames, no mask)"
    per = d.get("period", {})
    breath = f"breathing {per['hz']:.2f} Hz" if per.get("found") else "no breathing period"
    lines = [
        f"{out}: robust template {w}x{h} from {d.get('frames')} frames, {breath}, mask keeps "
        f"{d.get('kept_fraction', 0) * 100:.0f} % (shadow {d.get('shadow_pixels')}, texture "
        f"{d.get('texture_pixels')} px, v_th {d.get('v_th', 0):.1f}), {d.get('bank_entries')} bank entries"
    ]
    lines += [f"  warning: {m}" for m in d.get("warnings", [])]
    lines += [f"  not checked: {m}" for m in d.get("checks_skipped", [])]
    return "\n".join(lines)


def write_diagnostics(path: str | Path, t: tmpl.BuiltTemplate, out: str | Path) -> None:
    """The build's diagnostics as JSON at ``path`` ('-': stdout)."""
    doc = {"template": str(out), "roi": list(t.roi), "size": list(t.size), **t.diagnostics}
    text = json.dumps(doc, indent=2, allow_nan=False)
    if str(path) == "-":
        sys.stdout.write(text + "\n")
    else:
        Path(path).write_text(text + "\n")


def tracker_for(t: tmpl.BuiltTemplate, params: TrackerParams | None = None) -> PlaneTracker:
    """The online tracker for a built template: the plain one matches T_org alone, without
    prediction; the robust one its phase bank with the breathing pattern."""
    p = params or TrackerParams(
        predict=t.method == "robust" and bool(len(t.ml_xy)),
        refine_subpixel=t.method == "robust",  # the plain one is the paper's: the parabola's sub-pixel peak
    )
    fs = t.params.get("fps")
    mask = None if t.method == "plain" else t.mask
    return PlaneTracker(
        t.image, mask, p, t.ml_xy if p.predict else None, fs, entries=t.entries(), offsets=t.entry_offsets()
    )


def track_frames(tr: PlaneTracker, frames, ts) -> list[TrackOutput]:
    """Track every frame. The first is searched whole, and like any re-acquisition it is
    trusted only after ``reacquire_frames`` consistent matches: a first-frame look-alike must
    not start a treatment on the wrong structure."""
    return [tr.step(img, t) for img, t in zip(frames, ts, strict=True)]


def write_csv(path: str | Path, ts, outs: list[TrackOutput]) -> None:
    """TRAJ.csv, one row per frame (see the module's docstring)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "t_s", "x_px", "y_px", "score", "state"])
        for i, (t, o) in enumerate(zip(ts, outs, strict=True)):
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
