"""Every fault kind of bench/safety.py, injected into the running daemon (Service) with its
HIFU output on the simulated Modbus module in another process, its X axis on a simulated
CiA 402 drive and its Y axis on a simulated SCL drive on a pty: power on, one fault, and the
module's own log must show level 0 or enable off after it. The benchmark is run as a user runs
it (``python bench/safety.py``), with a few injections per kind (the benchmark runs 200 and
reports the times), and its JSON is checked."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.paths import REPO

pytestmark = pytest.mark.timeout(900)


def _run_bench(tmp_path, *args: str) -> dict:
    out = tmp_path / "safety.json"
    p = subprocess.run(
        [sys.executable, "bench/safety.py", *args, "--json", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=850,
    )
    assert out.exists(), p.stdout + p.stderr
    report = json.loads(out.read_text())
    assert p.returncode == 0 and not report["failed"], (p.stdout + p.stderr, report["failed"], report["why_failed"])
    return report


def test_every_fault_kind_turns_the_module_off(tmp_path):
    kinds = (
        "correlation_drop",
        "servo_error",
        "frozen_stream",
        "stale_frames",
        "deadline_miss",
        "drive_fault",
        "heartbeat_lost",
        "serial_silent",
        "modbus_failure",
        "modbus_silent",
        "readback_mismatch",
        "cycle_hung",
    )
    report = _run_bench(tmp_path, "--n", "3", "--kills", "0")
    for kind in kinds:
        fig = report["faults"].get(kind)
        assert fig and fig["n"] >= 1, f"{kind}: no measurement (skipped {report['skipped'].get(kind)})"
        assert 0 <= fig["max_ms"] < 1000, (kind, fig)


def test_sigkill_and_sigterm_of_a_whole_daemon_turn_the_module_off(tmp_path):
    # SIGKILL: the module's host watchdog; SIGTERM: the orderly stop, power off first
    report = _run_bench(tmp_path, "--n", "1", "--kinds", "process_killed,sigterm", "--kills", "2")
    assert report["faults"]["process_killed"]["n"] == 2 and report["faults"]["process_killed"]["max_ms"] < 500
    assert report["faults"]["sigterm"]["n"] == 2 and report["faults"]["sigterm"]["max_ms"] < 500
