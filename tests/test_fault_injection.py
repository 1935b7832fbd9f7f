"""Every fault kind of bench/safety.py, injected into the running daemon (Service) with its
HIFU output on the simulated Modbus module in another process, its X axis on a simulated
CiA 402 drive and its Y axis on a simulated SCL drive on a pty: power on, one fault, and the
module's own log must show level 0 or enable off after it. The benchmark's code, a few
injections per kind (the benchmark runs 200 and reports the times)."""

from __future__ import annotations

import asyncio
import importlib.util
import signal

import pytest

from .conftest import REPO

pytestmark = pytest.mark.timeout(900)


def _bench():
    spec = importlib.util.spec_from_file_location("niuts_bench_safety", REPO / "bench" / "safety.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_fault_kind_turns_the_module_off():
    bench = _bench()
    b = bench.Bench(3)
    asyncio.run(b.run_kinds(bench.KINDS))
    assert not b.failures, (b.failures, b.why)
    for kind in bench.KINDS:
        times = b.results.get(kind, [])
        assert times, f"{kind}: no measurement ({b.why.get(kind)}, skipped {b.skipped.get(kind)})"
        assert all(0 <= ms < 1000 for ms in times), (kind, times)


def test_sigkill_and_sigterm_of_a_whole_daemon_turn_the_module_off():
    bench = _bench()
    b = bench.Bench(1)
    asyncio.run(b.run_kills(2))  # SIGKILL: the module's host watchdog
    asyncio.run(b.run_kills(2, signal.SIGTERM, "sigterm"))  # SIGTERM: the orderly stop, power off first
    assert not b.failures, (b.failures, b.why)
    assert len(b.results["process_killed"]) == 2 and max(b.results["process_killed"]) < 500
    assert len(b.results["sigterm"]) == 2 and max(b.results["sigterm"]) < 500
