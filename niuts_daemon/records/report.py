"""``niuts report SESSION.h5``: a session recording as one PNG, in the manner of the NIUTS
paper's figures 10 and 11: the target's and the focus's trajectories, the correlation of every
plane, the servo error against its limit, and the HIFU level as the output read it back (hatched where
it was unknown), over time, with the faults and the
operator's mode changes marked."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def plot(session: str | Path, out: str | Path) -> dict:
    """Plot a session recording to the PNG ``out``; returns a summary: cycles, seconds
    recorded, irradiation time and time with the power unknown (s), the faults' kinds, and
    the number of cycles whose frames were dropped. ValueError when no cycles were recorded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niuts_daemon.records.session import read_session

    s = read_session(session)
    c = s["cycles"]
    if not c or len(c["t"]) == 0:
        raise ValueError(f"{session}: no cycles recorded")
    t = c["t"] - c["t"][0]
    cfg = s["config"]
    kind = cfg["target"]["kind"]
    limit = cfg["target"].get("error_limit_mm") or {"stone": 1.5, "tumour": 2.5}[kind]
    fig, ax = plt.subplots(4, 1, figsize=(11, 10), sharex=True, constrained_layout=True)
    for axis, col in zip("xyz", ("tab:red", "tab:green", "tab:blue"), strict=True):
        ax[0].plot(t, c[f"target_{axis}"], color=col, lw=1.2, label=f"target {axis}")
        ax[0].plot(t, c[f"focus_{axis}"], color=col, lw=0.8, ls="--", label=f"focus {axis}")
    ax[0].set_ylabel("position, base frame (mm)")
    ax[0].legend(ncol=6, fontsize=8, loc="upper right")
    ax[0].set_title(f"{Path(session).name}: {len(t)} cycles, {t[-1]:.1f} s, target {kind}")
    for name in s["planes"]:
        ax[1].plot(t, c[f"score_{name}"], lw=0.9, label=f"{name}")
    ax[1].axhline(cfg["target"]["min_correlation"], color="k", ls=":", lw=0.8, label="threshold")
    ax[1].set_ylabel("correlation")
    ax[1].set_ylim(0, 1.02)
    ax[1].legend(fontsize=8, loc="lower right")
    ax[2].plot(t, c["servo_error_mm"], color="k", lw=0.9, label="servo error (estimated)")
    if np.any(np.isfinite(c["true_error_mm"])):
        ax[2].plot(t, c["true_error_mm"], color="tab:purple", lw=0.7, alpha=0.7, label="true error (simulator)")
    ax[2].axhline(limit, color="tab:red", ls="--", lw=1, label=f"limit {limit} mm")
    ax[2].set_ylabel("error (mm)")
    ax[2].set_ylim(0, max(3 * limit, 0.1))
    ax[2].legend(fontsize=8, loc="upper right")
    on = (c["power_enable"] > 0) & (c["power_level"] > 0)
    ax[3].fill_between(
        t, 0, np.where(on, c["power_level"], 0), step="post", color="tab:orange", alpha=0.6, label="HIFU level"
    )
    unknown = ~np.isfinite(c["power_level"])  # no read-back from the output: nobody knew what it put out
    if np.any(unknown):
        ax[3].fill_between(
            t,
            0,
            1.0,
            where=unknown,
            step="post",
            color="0.55",
            alpha=0.35,
            hatch="//",
            label="power unknown (no read-back)",
        )
    ax[3].step(t, c["mode"] / 2.0, where="post", color="k", lw=0.8, label="mode (0 disarmed, 0.5 armed, 1 irradiating)")
    ax[3].set_ylabel("level (full scale)")
    ax[3].set_xlabel("time (s)")
    ax[3].set_ylim(0, 1.05)
    ax[3].legend(fontsize=8, loc="upper right")
    faults = [e for e in s["events"] if e.get("event") == "fault"]
    t0 = c["t"][0]
    for e in faults:
        for a in ax:
            a.axvline(e["t"] - t0, color="tab:red", lw=0.6, alpha=0.5)
        ax[3].text(e["t"] - t0, 1.0, e.get("kind", ""), rotation=90, fontsize=7, va="top", color="tab:red")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    on_s = float(np.sum(np.diff(t, append=t[-1])[on]))
    return {
        "png": str(out),
        "cycles": int(len(t)),
        "seconds": float(t[-1]),
        "irradiation_s": round(on_s, 3),
        "power_unknown_s": round(float(np.sum(np.diff(t, append=t[-1])[unknown])), 3),
        "faults": [e.get("kind") for e in faults],
        "frames_dropped": int(len(s["frames_dropped"])),
    }


def add_parser(sub) -> None:
    """Add ``niuts report`` to the CLI's subparsers ``sub``."""
    p = sub.add_parser(
        "report", help="plot a session recording (trajectory, correlation, servo error, power, faults) as PNG"
    )
    p.add_argument("session", help="a session recording (.h5, from `niuts ctl record on`)")
    p.add_argument("--out", help="PNG path (default: next to the session)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Carry out ``niuts report``: write the PNG, print the summary as JSON; 0 done, 1 failed."""
    out = args.out or str(Path(args.session).with_suffix(".png"))
    try:
        r = plot(args.session, out)
    except (OSError, KeyError, ValueError) as exc:
        print(f"niuts report: {args.session}: {exc}", file=sys.stderr)
        return 1
    except ImportError:
        print("niuts report needs matplotlib: pip install 'niuts[plot]'", file=sys.stderr)
        return 1
    print(json.dumps(r))
    return 0


__all__ = ["plot", "add_parser", "run"]
