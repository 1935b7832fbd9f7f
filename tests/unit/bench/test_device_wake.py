"""bench/device_wake.py measures what it says: periodic threads' lateness beside a busy one."""

from __future__ import annotations

import importlib.util
import sys

from tests.paths import REPO

_spec = importlib.util.spec_from_file_location("device_wake", REPO / "bench" / "device_wake.py")
dw = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(dw)


def test_every_wake_is_counted_and_the_switch_interval_is_restored(tmp_path):
    before = sys.getswitchinterval()
    r = dw.measure(0.0005, threads=2, period_s=0.01, seconds=0.3)
    assert sys.getswitchinterval() == before
    assert r["switch_interval_ms"] == 0.5
    assert 1 <= r["wakes"] <= 2 * 30  # two threads, at most 30 wakes each in 0.3 s
    lt = r["late_ms"]
    assert 0.0 <= lt["median"] <= lt["p99"] <= lt["p99.9"] <= lt["max"]
    out = tmp_path / "w.json"
    assert dw.main(["--intervals-ms", "1", "--threads", "1", "--seconds", "0.2", "--json", str(out)]) == 0
    assert out.exists()
