"""The figures of one simulated treatment, from the room's own records (pure: files in, numbers out).

* duty: the time the room's output module had power on (enable and level > 0) over the time
  the plan was fired, from ``module.jsonl`` (every change of the outputs, CLOCK_MONOTONIC);
* energy: the level (fraction of full scale) integrated over the fired window, against the
  plan's level times that window;
* the true error while power is on: per rendered frame (``truth.jsonl``) with power on, the
  distance from the HIFU focus to the tracked tissue (the room's target shifted by where the
  tissue under the ROI was at the pre-operative clip's start, when the focus was on it);
* the servo error: the same distance over every frame of the fired window, power on or off;
* faults latched (the daemon's treatment records), per minute, and why power was off;
* where the cycle's time went (the session recording's per-stage wall and CPU times), and
  which processes and threads used the cores meanwhile (``/proc``).

Used by ``bench/treatment.py``; tested on hand-made records in ``tests/unit/bench``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from safety.interlocks import POWER_STAGE_REASONS

Window = tuple[float, float]


def read_jsonl(path: str | Path) -> list[dict]:
    """Every JSON line of a file (blank lines skipped)."""
    return [json.loads(x) for x in Path(path).read_text().splitlines() if x.strip()]


def power_intervals(
    module_log: Sequence[dict], window: Window, full_scale: int = 32767
) -> list[tuple[float, float, float]]:
    """The (start, end, level fraction) pieces of the window during which the output was on,
    from the module's log of changes (each entry holds from its time until the next)."""
    t0, t1 = window
    if t1 <= t0:
        raise ValueError(f"empty fired window {window}")
    out = []
    log = sorted(module_log, key=lambda e: e["t"])
    for k, e in enumerate(log):
        start = max(e["t"], t0)
        end = min(log[k + 1]["t"] if k + 1 < len(log) else math.inf, t1)
        if end <= start or not (e["enable"] and e["level"] > 0):
            continue
        out.append((start, end, e["level"] / full_scale))
    return out


def duty_and_energy(module_log: Sequence[dict], window: Window, planned_level: float, full_scale: int = 32767) -> dict:
    """Duty (time on / time fired), on-periods, delivered and planned energy (level x s)."""
    pieces = power_intervals(module_log, window, full_scale)
    fired = window[1] - window[0]
    on_s = sum(b - a for a, b, _ in pieces)
    delivered = sum((b - a) * lv for a, b, lv in pieces)
    planned = planned_level * fired
    # a new on-period is one that does not start where the previous one ended (a level change is no pause)
    periods = sum(1 for k, p in enumerate(pieces) if k == 0 or p[0] > pieces[k - 1][1] + 1e-9)
    return {
        "fired_s": fired,
        "on_s": on_s,
        "duty": on_s / fired,
        "on_periods": periods,
        "delivered_level_s": delivered,
        "planned_level_s": planned,
        "energy_ratio": delivered / planned if planned > 0 else float("nan"),
    }


def tissue_shift(truth: Sequence[dict], reference_t: float) -> np.ndarray:
    """Where the tracked tissue is relative to the room's target: at the clip's reference frame
    (the template's ``reference_t``) the robot was at home with the focus on the tissue under
    the ROIs, so focus minus target then."""
    rows = [x for x in truth if x.get("target") is not None]
    if not rows:
        raise ValueError("the room's truth has no frame with a target")
    at = min(rows, key=lambda x: abs(x["t"] - reference_t))
    return np.asarray(at["focus"], float) - np.asarray(at["target"], float)


def true_errors(truth: Iterable[dict], shift: np.ndarray, window: Window) -> tuple[np.ndarray, np.ndarray]:
    """Per frame in the window: (focus-to-tissue distance mm, power on as the room saw it)."""
    errs, on = [], []
    for x in truth:
        if x.get("target") is None or not window[0] <= x["t"] <= window[1]:
            continue
        tissue = np.asarray(x["target"], float) + shift
        errs.append(float(np.linalg.norm(np.asarray(x["focus"], float) - tissue)))
        on.append(bool(x["enable"] and x["level"] > 0))
    return np.asarray(errs), np.asarray(on, bool)


def distribution(a: np.ndarray) -> dict:
    """median, p95, p99, max and n of a sample (None when empty)."""
    a = np.asarray(a, float)
    if a.size == 0:
        return {"median": None, "p95": None, "p99": None, "max": None, "n": 0}
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def faults_and_off_reasons(records: Sequence[dict], window: Window) -> dict:
    """Faults latched in the window (by kind, per minute) and, from the power changes, the time
    power was off per reason the daemon gave (an off interval counts for each of its reasons)."""
    t0, t1 = window
    kinds: dict[str, int] = {}
    for e in records:
        if e["event"] == "fault" and t0 <= e["t_mono"] <= t1:
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    powers = sorted((e for e in records if e["event"] == "power"), key=lambda e: e["t_mono"])
    off: dict[str, float] = {}
    for k, e in enumerate(powers):
        if e["enable"] and e["level"] > 0:
            continue
        a = max(e["t_mono"], t0)
        b = min(powers[k + 1]["t_mono"] if k + 1 < len(powers) else t1, t1)
        for r in e.get("reasons") or ["(none given)"]:
            if b > a:
                off[r.split(":")[0]] = off.get(r.split(":")[0], 0.0) + (b - a)
    n = sum(kinds.values())
    return {
        "faults": n,
        "faults_per_min": n / ((t1 - t0) / 60.0),
        "fault_kinds": kinds,
        "off_s_by_reason": dict(sorted(off.items(), key=lambda kv: -kv[1])),
    }


def off_reasons_from_cycles(cycles: dict, verdicts: Sequence[str], window: Window) -> dict:
    """The time power was off in the window, from the session recording's own cycles (each
    cycle's power as the output read it back after its write, NaN (unknown) counting as off,
    and its verdict, held until the next cycle; the last until the window's end): per reason
    (an off cycle counts for each of its reasons) and per cause (each off cycle once, under the
    first of: a latched fault, not irradiating, the verdict's first reason that is not the
    power stage's (``safety.interlocks.POWER_STAGE_REASONS``), its first), so the causes add up
    to the off time. The treatment record cannot say this: it logs a power change only when
    the level or the enable changes, so an off that starts off, or whose reasons change while
    it stays off, keeps the reason it started with."""
    t0, t1 = window
    t = np.asarray(cycles.get("t", ()), dtype=float)
    on = (np.asarray(cycles.get("power_enable", ())) > 0) & (np.asarray(cycles.get("power_level", ())) > 0)
    if not verdicts and len(t):  # a session file without them: the off time, with no reason
        verdicts = ["(no verdict recorded)"] * len(t)
    if len(verdicts) != len(t) or len(on) != len(t):
        raise ValueError(f"{len(verdicts)} verdicts and {len(on)} power readings for {len(t)} cycles")
    by_reason: dict[str, float] = {}
    by_cause: dict[str, float] = {}
    off_s = 0.0
    for k in range(len(t)):
        a = max(t[k], t0)
        b = min(t[k + 1] if k + 1 < len(t) else t1, t1)
        if b <= a or on[k]:
            continue
        names = [r.split(":")[0] for r in (verdicts[k] or "").split(",") if r] or ["(none given)"]
        dt = float(b - a)
        off_s += dt
        for n in dict.fromkeys(names):
            by_reason[n] = by_reason.get(n, 0.0) + dt
        cause = next((c for c in ("fault_latched", "not_irradiating") if c in names), None)
        if cause is None:  # what the power stage's zero follows from (a lost target has no error bound)
            cause = next((n for n in names if n not in POWER_STAGE_REASONS), names[0])
        by_cause[cause] = by_cause.get(cause, 0.0) + dt

    def ranked(d: dict[str, float]) -> dict[str, float]:
        return dict(sorted(d.items(), key=lambda kv: -kv[1]))

    return {"off_s": float(off_s), "off_s_by_reason": ranked(by_reason), "off_s_by_cause": ranked(by_cause)}


def estimate_vs_truth(
    cycles: dict[str, np.ndarray], truth: Sequence[dict], shift: np.ndarray, window: Window, max_age_s: float
) -> dict:
    """The daemon's servo-error estimate against the room's truth for the frame it was made
    from (the newest frame rendered before the cycle ended, within ``max_age_s``): the
    distribution of |estimate - true| (mm), over cycles with an estimate."""
    rows = sorted((x for x in truth if x.get("target") is not None), key=lambda x: x["t"])
    if not rows or "t" not in cycles:
        return {"abs_diff_mm": distribution(np.zeros(0)), "under_mm": distribution(np.zeros(0))}
    ts = np.asarray([x["t"] for x in rows])
    diff, under = [], []
    for t, e in zip(cycles["t"], cycles["servo_error_mm"], strict=True):
        if not (window[0] <= t <= window[1]) or not np.isfinite(e):
            continue
        k = int(np.searchsorted(ts, t, side="right")) - 1
        if k < 0 or t - ts[k] > max_age_s:
            continue
        x = rows[k]
        true = float(np.linalg.norm(np.asarray(x["focus"], float) - np.asarray(x["target"], float) - shift))
        diff.append(abs(float(e) - true))
        under.append(true - float(e))  # > 0: the estimate said less than the truth (the side that matters)
    return {"abs_diff_mm": distribution(np.asarray(diff)), "under_mm": distribution(np.asarray(under))}


__all__ = [
    "read_jsonl",
    "power_intervals",
    "duty_and_energy",
    "tissue_shift",
    "true_errors",
    "distribution",
    "faults_and_off_reasons",
    "off_reasons_from_cycles",
    "estimate_vs_truth",
]


def stage_profile(cycles: dict, window: Window, budget_ms: float) -> dict:
    """Where the cycle's time went in the window, from the session recording's per-stage
    columns (``stage_S_ms`` wall clock, ``cpu_S_ms`` the loop thread's CPU time): per stage the
    wall and CPU median / p99, and, over the late cycles (longer than ``budget_ms``), how much
    of their time the loop was not running (descheduled or waiting: wall - CPU) and the stage
    that lost the most. A recording without the columns (an older daemon) gives {}."""
    t = np.asarray(cycles.get("t", []), float)
    if "cycle_ms" not in cycles or "stage_track_ms" not in cycles or t.size == 0:
        return {}
    sel = (t >= window[0]) & (t <= window[1])
    out: dict = {"cycles": int(sel.sum()), "stages": {}}
    stages = [k[len("stage_") : -len("_ms")] for k in cycles if k.startswith("stage_") and k.endswith("_ms")]
    for st in stages:
        wall = np.asarray(cycles[f"stage_{st}_ms"], float)[sel]
        row = {"wall_ms": distribution(wall[np.isfinite(wall)])}
        if f"cpu_{st}_ms" in cycles:
            cpu = np.asarray(cycles[f"cpu_{st}_ms"], float)[sel]
            row["cpu_ms"] = distribution(cpu[np.isfinite(cpu)])
        out["stages"][st] = row
    cyc = np.asarray(cycles["cycle_ms"], float)[sel]
    late = np.isfinite(cyc) & (cyc > budget_ms)
    worked = [st for st in stages if st != "acquire" and f"cpu_{st}_ms" in cycles]
    lost = {
        st: np.asarray(cycles[f"stage_{st}_ms"], float)[sel] - np.asarray(cycles[f"cpu_{st}_ms"], float)[sel]
        for st in worked
    }
    cpu_all = sum(np.nan_to_num(np.asarray(cycles[f"cpu_{st}_ms"], float)[sel]) for st in worked)
    n_late = int(late.sum())
    out["late"] = {
        "n": n_late,
        "cpu_ms": distribution(np.asarray(cpu_all)[late]) if n_late else distribution(np.array([])),
        "not_running_ms": distribution(np.asarray(cyc - cpu_all)[late]) if n_late else distribution(np.array([])),
        # the stage whose wall - CPU was the largest, per late cycle: where the loop was held up
        "held_up_in": {
            st: int(n)
            for st, n in zip(
                worked,
                np.bincount(
                    np.nanargmax(np.stack([np.nan_to_num(lost[s][late], nan=-1.0) for s in worked]), axis=0),
                    minlength=len(worked),
                )
                if n_late
                else [0] * len(worked),
                strict=True,
            )
            if n
        },
    }
    return out


def proc_stat(pid: int) -> tuple[str, int] | None:
    """(name, utime + stime in clock ticks) of a process."""
    try:
        s = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = s[s.rindex(")") + 2 :].split()
    return s[s.index("(") + 1 : s.rindex(")")], int(rest[11]) + int(rest[12])


def process_tree(root: int) -> list[int]:
    """``root`` and every process descended from it (Linux /proc)."""
    parent: dict[int, int] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                rest = (p / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            parent[int(p.name)] = int(rest[1])
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(c for c, pp in parent.items() if pp == pid)
    return out


def cpu_snapshot(roots: dict[str, int]) -> dict[str, int]:
    """CPU clock ticks used so far by every process under each named root, its threads together
    (keyed "root" or "root:child"; Python 3.11 names no thread in /proc); compare two with
    :func:`cpu_shares`."""
    snap: dict[str, int] = {}
    for label, root in roots.items():
        for pid in process_tree(root):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            st = proc_stat(pid)  # the process's own and its threads' time, ended threads included
            if st is not None:
                proc = (
                    f"{label}:{_proc_label([a.decode(errors='replace') for a in cmd if a])}" if pid != root else label
                )
                snap[proc] = snap.get(proc, 0) + st[1]
    return snap


def _proc_label(args: list[str]) -> str:
    """A short name for a child process from its command line (the renderer is a spawn child)."""
    text = " ".join(args)
    if "spawn_main" in text:
        return "spawned worker"
    for a in args:
        if a.startswith(("niuts_daemon.", "simroom.")):
            return a
    return Path(args[0]).name if args else "?"


def cpu_shares(before: dict, after: dict, seconds: float) -> dict[str, float]:
    """Per process, the percent of one core used between two :func:`cpu_snapshot` (under
    0.5 % left out), largest first; ``total`` their sum."""
    hz = os.sysconf("SC_CLK_TCK")
    rows = {k: 100.0 * (v - before.get(k, 0)) / hz / seconds for k, v in after.items() if seconds > 0}
    kept = {k: round(v, 1) for k, v in sorted(rows.items(), key=lambda kv: -kv[1]) if v >= 0.5}
    kept["total"] = round(sum(rows.values()), 1)
    return kept
