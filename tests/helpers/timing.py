"""Timing limits relaxed for tests that share a loaded 2-core machine with the simulated room."""

from __future__ import annotations


def patient_timing(d: dict) -> dict:
    """A daemon configuration with its timing limits relaxed for the shared 2-core machine.

    For the tests that run the simulated room and the daemon as processes beside each other
    (test_end_to_end, test_calibrated_treatment): they are about what the system does, not how
    fast (bench/safety.py times every off path at the real limits, bench/treatment.py counts the
    faults the real limits latch). On a loaded 2-core machine, late frames, a drive's late
    heartbeat or a slow Modbus reply otherwise latch faults every second, stop the robot and keep
    power off for most of a treatment: a CI run's end-to-end test latched 356 faults, 65 % of them
    the drives' heartbeat consumers (EMCY 0x8130), and never finished its plan. What the
    relaxed limits leave: frames later than ``stale_off_periods`` still turn power off at once;
    the guard still turns power off for a killed, frozen (300 ms) or stalled daemon."""
    d["service"] |= {"cycle_budget_ms": 100.0, "stale_frame_periods": 5.0, "watchdog_ms": 300.0}
    d["guard"] = d.get("guard", {}) | {"guard_ms": 300.0}
    d["hifu"]["write_timeout_ms"] = 200.0
    d["hifu"]["output"] |= {"timeout_s": 0.3, "watchdog_timeout_ms": 600.0}
    for axis in d["motion"]["axes"]:
        axis["max_status_age_ms"] = 400.0
        drive = axis["drive"]
        if drive["backend"] == "cia402":
            drive["max_heartbeat_age_ms"] = 400.0
            drive["bus"]["master_heartbeat_consumer_ms"] = 400
        elif drive["backend"] == "scl":
            drive["reply_timeout_ms"] = 400.0
    focus = d.get("focus", {}).get("driver", {})
    if focus.get("backend") == "uart":
        focus["reply_timeout_ms"] = 400.0
    return d


def loaded_machine(d: dict) -> dict:
    """The built-in simulator's configuration (30 frames/s, the room rendering in its own
    process beside the daemon) with the limits a loaded machine breaks relaxed, for in-process
    service tests about what happens, not how fast: a 30 ms cycle budget (still within the 33 ms
    period), a 150 ms cycle watchdog, stale frames latched at 5 periods, axis reports 400 ms old.
    Beside two other jobs (load 3), the real limits latched a late frame, a stale axis report, a
    deadline miss or a silent cycle before power could come on."""
    d["service"] |= {"cycle_budget_ms": 30.0, "stale_frame_periods": 5.0, "watchdog_ms": 150.0}
    if "guard" in d:
        d["guard"] |= {"guard_ms": 150.0}
    for axis in d["motion"]["axes"]:
        axis["max_status_age_ms"] = 400.0
    return d
