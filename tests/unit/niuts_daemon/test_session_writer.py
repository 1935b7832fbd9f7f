"""The session recording's HDF5 work runs in a writer process of its own: h5py holds the
interpreter lock through every call, and in a thread of the daemon its flushes took the lock
from the cycle's thread (bench/treatment.py: most of the late cycles at 15 frames/s). What the
daemon keeps is a thread that hands the writer blocks; a file that cannot be made is refused by
name, a writer that dies stops the recording and not the treatment."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from niuts_daemon.records.session import SessionRecorder, read_session
from tests.unit.niuts_daemon.cycle_rig import Rig


async def test_the_writer_is_another_process_and_the_file_holds_every_cycle_and_frame(tmp_path: Path):
    async with Rig() as rig:
        rec = SessionRecorder(tmp_path / "s.h5", rig.cfg, frames_every=2)
        try:
            assert rec._proc.pid is not None and rec._proc.pid != os.getpid() and rec._proc.is_alive()
            rig.controls.tracking = True
            rig.cycle.on_outcome = lambda out: rec.add(out, rig.supervisor.mode.value, rig.power.output)
            rec.event("note", text="before the cycles")
            outs = [await rig.step() for _ in range(10)]
        finally:
            st = rec.close()
        assert not rec._proc.is_alive() and st["error"] is None
        assert st["cycles"] == 10 and st["frames"] == 5  # every second cycle's frames
        s = read_session(tmp_path / "s.h5")
        assert list(s["cycles"]["seq"]) == [o.seq for o in outs]
        assert s["cycles"]["stage_track_ms"].shape == (10,) and (s["cycles"]["cpu_track_ms"] >= 0).all()
        assert s["events"][0]["event"] == "note" and len(s["frames_dropped"]) == 0
        assert s["planes"] == [p.name for p in rig.cfg.imaging.planes]


def test_a_file_that_cannot_be_made_is_refused_by_name():
    rig = Rig(watchdog=False)
    with pytest.raises(OSError, match="/dev/full: cannot record"):  # a full disk
        SessionRecorder("/dev/full", rig.cfg)


async def test_a_writer_that_dies_stops_the_recording_not_the_cycle(tmp_path: Path):
    async with Rig() as rig:
        rec = SessionRecorder(tmp_path / "s.h5", rig.cfg)
        rec.flush_s = 0.05
        rig.controls.tracking = True
        rig.cycle.on_outcome = lambda out: rec.add(out, rig.supervisor.mode.value, rig.power.output)
        await rig.step(3)
        rec._proc.kill()
        t_end = time.monotonic() + 10.0
        while rec.status()["error"] is None and time.monotonic() < t_end:
            await rig.step()  # the cycle goes on, and add() never raises
        t0 = time.monotonic()
        st = rec.close()
        assert st["error"], "the dead writer is reported"
        n = st["cycles"]
        await rig.step()
        assert rec.status()["cycles"] == n  # nothing queued for a recording that has stopped
        assert time.monotonic() - t0 < 5.0 and not rec._thread.is_alive()


async def test_a_stop_signal_to_the_whole_service_does_not_end_the_writer_before_the_close(tmp_path: Path):
    """systemd's stop sends SIGTERM to every process of the service at once, a terminal sends
    SIGINT or SIGHUP to its process group: the daemon's orderly stop still writes the last
    rows and closes the file, so the writer outlives the signal until then."""
    import signal

    async with Rig() as rig:
        rec = SessionRecorder(tmp_path / "s.h5", rig.cfg)
        rig.controls.tracking = True
        rig.cycle.on_outcome = lambda out: rec.add(out, rig.supervisor.mode.value, rig.power.output)
        await rig.step(3)
        pid = rec._proc.pid
        assert pid is not None
        for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM):
            os.kill(pid, sig)
        time.sleep(0.3)
        assert rec._proc.is_alive()
        await rig.step(4)  # the last cycles, after the signal
        st = rec.close()
    assert st["error"] is None and st["cycles"] == 7
    assert len(read_session(tmp_path / "s.h5")["cycles"]["seq"]) == 7
