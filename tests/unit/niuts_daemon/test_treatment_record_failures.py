"""The treatment record on a full disk (/dev/full): no write raises, the failure is reported
once per episode, the totals still count, and close never raises."""

from __future__ import annotations

import io
import os

from niuts_daemon import logs
from niuts_daemon.records.treatment import TreatmentRecord, read


def test_a_record_on_a_full_disk_reports_once_and_never_raises(tmp_path):
    failures = []
    rec = TreatmentRecord(tmp_path, session="t", on_failure=failures.append)
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, rec._fd)  # the disk fills up under the open record
    os.close(full)
    assert rec.write("spot_done", index=0) is False
    rec.power(0.5, True, ())
    rec.mode("ARMED", "IRRADIATING")
    rec.fault("stale_frames", "x")
    rec.close("stop")
    assert len(failures) == 1 and "No space left on device" in failures[0]
    assert rec.lines_lost >= 5 and rec.on_periods == 1
    assert [e["event"] for e in read(rec.path)] == ["session_start"]


def test_the_log_stream_never_raises_and_reports_the_failure():
    class Full(io.StringIO):
        def write(self, s):
            raise OSError(28, "No space left on device")

    seen = []
    old = logs.on_failure
    logs.on_failure = seen.append
    try:
        logs.configure("json", "info", stream=Full())
        import structlog

        structlog.get_logger("t").error("boom", x=1)  # must not raise
        structlog.get_logger("t").error("again")
    finally:
        logs.on_failure = old
        logs.configure("json", "warning")
    assert len(seen) == 1 and "No space left" in seen[0]
