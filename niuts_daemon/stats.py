"""Latency statistics: median, p99, max over a run or over a window."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def summarize(values) -> dict[str, float]:
    """{"median", "p99", "max", "n"} of a sequence of numbers (NaN when empty)."""
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def write_json(path: str | Path, figures: dict) -> None:
    """A benchmark's figures as indented JSON (creating the folder)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(figures, indent=2))
