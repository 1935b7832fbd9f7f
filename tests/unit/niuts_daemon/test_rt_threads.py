"""Under ``chrt -f -R`` (SCHED_FIFO with reset-on-fork, as the unit runs the daemon) the threads
that guard the loop get SCHED_FIFO above it; other threads stay at normal scheduling."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from tests.paths import REPO

CODE = """
import threading, time, json
import can
from niuts_daemon import rt
stop = threading.Event()
ts = [threading.Thread(target=stop.wait, name=n) for n in ("cycle-watchdog", "session-recorder")]
for t in ts: t.start()
# python-can's own notifier thread, named as the installed python-can names it
bus = can.Bus(interface="virtual", channel="rt-test")
notifier = can.Notifier(bus, [])
ts += [t for t in threading.enumerate() if t not in ts and t is not threading.main_thread()]
before = {t.name: rt.policy_of(t.native_id)[0] for t in ts}
got = rt.raise_threads()
after = {t.name: list(rt.policy_of(t.native_id)) for t in ts}
stop.set()
notifier.stop()
bus.shutdown()
print(json.dumps({"before": before, "got": got, "after": after, "loop": list(rt.policy_of(0))}))
"""


def _can_fifo() -> bool:
    if shutil.which("chrt") is None:
        return False
    return subprocess.run(["chrt", "-f", "10", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _can_fifo(), reason="SCHED_FIFO is not allowed here")
def test_the_watchdog_and_can_listener_threads_run_above_the_loop():
    import json

    out = subprocess.run(
        ["chrt", "-f", "-R", "20", sys.executable, "-c", CODE], capture_output=True, text=True, cwd=REPO, check=True
    )
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["loop"] == ["fifo", 20]
    assert r["before"]["cycle-watchdog"] == "other"  # what reset-on-fork does to a thread: below the loop
    assert r["after"]["cycle-watchdog"] == ["fifo", 25]
    listener = [n for n in r["after"] if n not in ("cycle-watchdog", "session-recorder")]
    assert len(listener) == 1, r  # the notifier's one thread
    assert r["after"][listener[0]] == ["fifo", 25], r
    assert r["after"]["session-recorder"][0] == "other"  # not a guard: stays out of the real-time slot


def test_nothing_changes_when_the_loop_is_not_real_time():
    from niuts_daemon import rt

    if rt.policy_of(0)[0] != "other":
        pytest.skip("this test process runs real-time")
    assert rt.raise_threads() == {}
