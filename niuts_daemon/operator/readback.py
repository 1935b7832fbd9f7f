"""The HIFU output as the device last reported it, for the operator: status, ``watch``, the
session recording and the report.

The power output's ``output`` is what the cycle last wrote and saw confirmed; after a pulled
cable it stays at that value while the module, on its own host watchdog, has long turned its
outputs off. The operator must see what the device says, or that nobody knows: the level and
enable as last *read back*, with the age of that read, and ``unknown`` while the link is down
or the last read-back is older than :data:`STALE_S`. This is for people to read; no safety
decision is taken from it (the interlocks and the verified write are the cycle's).
"""

from __future__ import annotations

import math
import time

from drivers.base import PowerOutput

STALE_S = 1.0  # the cycle reads the output back every frame (33 ms); a second without one is not "now"


def power_status(power: PowerOutput, now: float | None = None) -> dict:
    """``{"state": "on"|"off"|"unknown", "level", "enable", "age_s", "why"?}`` from the
    device's own read-back (``power.read_back``); level and enable are None when unknown."""
    rb = power.read_back
    now = time.monotonic() if now is None else now
    if rb is None:
        return {
            "state": "unknown",
            "level": None,
            "enable": None,
            "age_s": None,
            "why": f"no read-back from {power.name}: its link is down",
        }
    level, enable, t = rb
    age = max(0.0, now - t)
    if age > STALE_S:
        return {
            "state": "unknown",
            "level": None,
            "enable": None,
            "age_s": round(age, 3),
            "why": f"the last read-back is {age:.1f} s old",
        }
    return {
        "state": "on" if enable and level > 0 else "off",
        "level": round(float(level), 4),
        "enable": bool(enable),
        "age_s": round(age, 4),
    }


def power_row(power: PowerOutput, now: float | None = None) -> tuple[float, float, float]:
    """(level, enable, age_s) as numbers for a recording: NaN for level and enable when unknown
    (the age stays, when there was a read-back at all)."""
    s = power_status(power, now)
    age = math.nan if s["age_s"] is None else float(s["age_s"])
    if s["state"] == "unknown":
        return math.nan, math.nan, age
    return float(s["level"]), float(s["enable"]), age


def describe(p: dict) -> str:
    """One line for a terminal: ``ON level 0.50``, ``off`` or ``UNKNOWN (why)``, with the age."""
    if not isinstance(p, dict) or p.get("state") == "unknown" or p.get("level") is None:
        why = p.get("why") if isinstance(p, dict) else None
        return f"UNKNOWN ({why})" if why else "UNKNOWN"
    age = p.get("age_s")
    when = f" (read back {age * 1e3:.0f} ms ago)" if isinstance(age, (int, float)) else ""
    if p.get("enable") and p.get("level", 0) > 0:
        return f"ON level {p['level']:.2f}{when}"
    return f"off{when}"


__all__ = ["STALE_S", "power_status", "power_row", "describe"]
