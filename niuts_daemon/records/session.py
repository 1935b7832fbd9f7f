"""Session recordings: every cycle's tracker outputs, servo error, verdict, power, joints and
commands, the frames of every plane, and the events (faults, mode changes, operator commands),
with CLOCK_MONOTONIC timestamps, in one HDF5 file (h5py) that any HDF5 tool can open.

Recording never blocks the cycle: the cycle hands each outcome to :meth:`SessionRecorder.add`,
which only appends to in-memory queues; a thread hands them in blocks to a writer *process*,
which does the HDF5 work. h5py holds the interpreter lock through every call, and in a thread
of the daemon each block's ~170 calls (a resize and a write per column) took the lock from the
cycle's thread in 1 ms slices: the flush every 0.5 s made most of the late cycles of
``bench/treatment.py`` (at 15 frames/s: 52 late cycles in 45 s with it, 6 without; 62 faults
a minute against 4). The frames' queue is bounded: when the disk cannot keep up, frames are
dropped from the recording and each drop is recorded (``/frames_dropped``, the cycle numbers);
the per-cycle numbers are small and are always kept.

Layout::

    /cycles          table: t, seq, cycle_ms, deadline_met, mode, power_level, power_enable (as the
                     output last read them back; NaN: unknown, its link down), power_age_ms,
                     servo_error_mm, error_x/y/z, target_x/y/z, focus_x/y/z, true_error_mm,
                     q_0.., setpoint_0.., pose_RC (the end-effector pose at the frames' capture,
                     4x4, row R column C: places the images), per plane score_P, state_P, u_P, v_P,
                     and per stage S (timing.STAGES) stage_S_ms (wall clock; acquire: the frames' age
                     at the cycle's start) and cpu_S_ms (the loop thread's CPU time in it)
    /verdicts        the reasons power was off, per cycle (a string, "" when on)
    /frames/P        (n, height, width) uint8, chunked and compressed; /frames/P_seq (the cycle), P_t (its
                     capture time, CLOCK_MONOTONIC)
    /frames_dropped  cycle numbers whose frames were dropped
    /events          JSON lines (string dataset)
    attrs            config (JSON), started (wall clock), planes
"""

from __future__ import annotations

import collections
import json
import multiprocessing
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np
import structlog

from niuts_daemon.timing import STAGES

log = structlog.get_logger("recording")

MODES = {"DISARMED": 0, "ARMED": 1, "IRRADIATING": 2}
STATES = {"idle": 0, "tracking": 1, "reacquiring": 2, "lost": 3}


def _state_code(s) -> int:
    v = getattr(s, "value", s)
    return STATES.get(str(v), 9)


class SessionRecorder:
    """Records one session to an HDF5 file (layout in the module docstring): the cycle hands it
    outcomes and events without ever blocking, a thread hands them in blocks to the writer
    process, which writes them. ``frames_every``:
    keep the frames of every n-th cycle; ``queue_frames``: how many cycles' frames may wait
    for the writer before they are dropped."""

    def __init__(self, path: str | Path, cfg, queue_frames: int = 256, frames_every: int = 1):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg
        self.planes = [p.name for p in cfg.imaging.planes]
        self.joints = [j.name for j in cfg.robot.joints]
        self.frames_every = frames_every
        self._rows: collections.deque = collections.deque()
        self._frames: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._events: collections.deque = collections.deque()
        self.dropped: list[int] = []
        self.cycles = 0
        self.frames_written = 0
        self._stop = threading.Event()
        self.error: str | None = None
        attrs = {
            "config": cfg.model_dump_json(),
            "started": time.time(),
            "planes": json.dumps(self.planes),
            "joints": json.dumps(self.joints),
        }
        # spawned, not forked: the daemon has threads (and a forked h5py is not safe)
        ctx = multiprocessing.get_context("spawn")
        self._conn, theirs = ctx.Pipe()
        self._proc = ctx.Process(
            target=_writer_main, args=(theirs, str(self.path), attrs, self.planes), name="session-writer", daemon=True
        )
        self._proc.start()
        theirs.close()
        try:
            ready = self._conn.recv() if self._conn.poll(self.start_timeout_s) else ("error", "no reply in time")
        except (EOFError, OSError) as exc:
            ready = ("error", f"the writer process ended: {exc!r}")
        if ready[0] != "ready":  # the file cannot be created: said now, by the command that asked
            self._end_writer()
            raise OSError(f"{self.path}: cannot record: {ready[1]}")
        self._thread = threading.Thread(target=self._run, name="session-recorder", daemon=True)
        self._thread.start()

    #: how long the writer process may take to start and create the file, s
    start_timeout_s = 30.0

    # -- the cycle's side: never blocks -----------------------------------------------------
    def add(self, out, mode: str, power: tuple) -> None:
        """One cycle: ``power`` is (level, enable[, age_s]) as the output last read it back
        (NaN where unknown)."""
        if self.error is not None:  # the recording has stopped: nothing would write the rows
            return
        est = out.estimate
        age = power[2] if len(power) > 2 else float("nan")
        row = {
            "t": out.t_end,
            "seq": out.seq,
            "cycle_ms": out.cycle_ms,
            "deadline_met": out.deadline_met,
            "mode": MODES.get(mode, 9),
            "power_level": power[0],
            "power_enable": _f(power[1]),
            "power_age_ms": _f(age * 1e3),
            "servo_error_mm": _f(est.error_norm if est is not None else None),
            "true_error_mm": _f(out.true_error_mm),
        }
        for name, v in (
            ("error", est.error_mm if est is not None else None),
            ("target", est.target_mm if est is not None else None),
            ("focus", est.focus_mm if est is not None else None),
        ):
            for k, c in enumerate("xyz"):
                row[f"{name}_{c}"] = _f(v[k] if v is not None else None)
        for k in range(len(self.joints)):
            row[f"q_{k}"] = _f(out.q[k] if k < len(out.q) else None)
            sp = out.command.setpoint
            row[f"setpoint_{k}"] = _f(sp[k] if sp is not None else None)
        pose = getattr(out, "base_from_ee", None)
        for r in range(4):
            for j in range(4):
                row[f"pose_{r}{j}"] = _f(pose[r, j] if pose is not None else None)
        for k, name in enumerate(self.planes):
            tr = out.planes[k] if k < len(out.planes) else None
            row[f"score_{name}"] = _f(tr.score if tr is not None else None)
            row[f"state_{name}"] = _state_code(tr.state) if tr is not None else 0
            pos = tr.pos if tr is not None else None
            row[f"u_{name}"] = _f(pos[0] if pos is not None else None)
            row[f"v_{name}"] = _f(pos[1] if pos is not None else None)
        cpu = getattr(out, "stage_cpu_ms", {})
        for st in STAGES:  # which stage overran, and whether it worked or waited (wall - CPU)
            row[f"stage_{st}_ms"] = _f(out.stage_ms.get(st))
            if st != "acquire":
                row[f"cpu_{st}_ms"] = _f(cpu.get(st))
        self._rows.append((row, ",".join(out.verdict.reasons)))
        self.cycles += 1
        if out.frames and out.seq % self.frames_every == 0:
            try:
                # each frame stamped with its own capture time: a scan's poses are interpolated to it
                caps = [f.t_capture for f in out.frames]
                self._frames.put_nowait((out.seq, caps, [f.image for f in out.frames]))
            except queue.Full:
                self.dropped.append(out.seq)

    def event(self, _event: str, **data) -> None:
        """Record an event (a fault, a mode change, an operator command) with its data, stamped
        with CLOCK_MONOTONIC now (s); never blocks."""
        if self.error is not None:
            return
        self._events.append(json.dumps({"t": time.monotonic(), "event": _event, **data}, default=str))

    def status(self) -> dict:
        """The recording so far: its file, cycles and frames written, frames dropped, and the
        writer's error (None while it works)."""
        return {
            "file": str(self.path),
            "cycles": self.cycles,
            "frames": self.frames_written,
            "frames_dropped": len(self.dropped),
            "error": self.error,
        }

    def close(self) -> dict:
        """Finish the recording: the writer writes what is queued and closes the file (waiting
        up to 30 s for it); returns the final :meth:`status`."""
        self._stop.set()
        self._thread.join(timeout=30)
        if self._thread.is_alive() and self.error is None:  # a writer that hangs (a stalled disk)
            self.error = "the recording's writer did not finish within 30 s: the file may be incomplete"
            log.error("recording_failed", file=str(self.path), error=self.error)
        return self.status()

    # -- the thread that feeds the writer process --------------------------------------------
    #: how often what has queued goes to the writer, s: in blocks, a few a second
    flush_s = 0.5
    #: cycles' frames per message to the writer (two 400 x 300 planes: about 2 MB, a millisecond to pickle)
    frames_per_send = 8

    def _run(self) -> None:
        try:
            while True:
                stopping = self._stop.is_set()
                self._stop.wait(self.flush_s)
                self._replies()
                batch = []
                while True:
                    try:
                        batch.append(self._frames.get_nowait())
                    except queue.Empty:
                        break
                rows = [self._rows.popleft() for _ in range(len(self._rows))]
                events = [self._events.popleft() for _ in range(len(self._events))]
                if self.error is None and (rows or events):
                    self._conn.send(("block", rows, events, []))
                # the frames a few at a time: pickling a backlog of them in one message would
                # hold the interpreter lock for tens of milliseconds
                for k in range(0, len(batch), self.frames_per_send):
                    if self.error is None:
                        self._conn.send(("block", [], [], batch[k : k + self.frames_per_send]))
                if stopping and self._frames.empty() and not self._rows and not self._events:
                    break
            if self.error is None:
                self._conn.send(("close", list(self.dropped)))
                t_end = time.monotonic() + 25.0
                while self._replies(wait_s=max(0.0, t_end - time.monotonic())) not in ("closed", "error"):
                    if time.monotonic() >= t_end:
                        raise TimeoutError("the writer did not close the file within 25 s")
        except Exception as exc:  # the writer is gone (killed, crashed): the recording stops, the treatment does not
            if self.error is None:
                self.error = repr(exc)
                log.error("recording_failed", file=str(self.path), error=self.error)
        finally:
            self._end_writer()

    def _replies(self, wait_s: float = 0.0) -> str | None:
        """Read what the writer said (frames written, an error, closed), waiting up to
        ``wait_s`` for the first word; the last kind read (None: nothing)."""
        kind = None
        while self._conn.poll(wait_s):
            wait_s = 0.0
            msg = self._conn.recv()
            kind = msg[0]
            if kind in ("written", "closed"):
                self.frames_written = msg[1]
            elif kind == "error" and self.error is None:  # a full disk, an I/O error
                self.error = msg[1]
                log.error("recording_failed", file=str(self.path), error=self.error)
            if kind in ("closed", "error"):
                break
        return kind

    def _end_writer(self) -> None:
        try:
            self._conn.close()
        except OSError:
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)


#: after a SIGTERM, how long the writer waits for the daemon's close before it closes the file, s
TERM_GRACE_S = 5.0


def _writer_main(conn, path: str, attrs: dict, planes: list[str]) -> None:
    """The writer process: creates the file, writes each block it is sent, closes the file.
    Below the daemon: normal scheduling (a daemon started under ``chrt`` is inherited) and nice 10.

    It ends with the daemon's close, or when the daemon's end of the pipe closes. A signal to
    the whole service (systemd's SIGTERM at stop, a terminal's SIGINT or SIGHUP) must not end it
    first: the daemon's orderly stop still sends the last rows and the close. SIGINT and SIGHUP
    are ignored; after a SIGTERM (also multiprocessing's own at the daemon's exit) it closes the
    file within ``TERM_GRACE_S`` if the daemon has not by then."""
    import signal

    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(10)
    except (AttributeError, OSError):
        pass
    term_at: list[float] = []
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: term_at.append(time.monotonic()))
    import h5py

    try:
        f = h5py.File(path, "w")
        for k, v in attrs.items():
            f.attrs[k] = v
    except Exception as exc:
        conn.send(("error", repr(exc)))
        return
    conn.send(("ready",))
    w = _H5Writer(f, planes)
    try:
        while True:
            if term_at and time.monotonic() - term_at[0] > TERM_GRACE_S:
                break  # told to stop, and the daemon did not close in time: keep what was written
            try:
                if not conn.poll(0.2):
                    continue
                msg = conn.recv()
            except (EOFError, OSError):  # the daemon is gone: keep what was written
                break
            if msg[0] == "block":
                w.rows(msg[1])
                w.events(msg[2])
                w.frames(msg[3])
                conn.send(("written", w.frames_written))
            elif msg[0] == "close":
                d = f.create_dataset("frames_dropped", data=np.asarray(msg[1], dtype=np.int64))
                d.attrs["why"] = "the writer could not keep up; the cycle is never held up for the recording"
                f.close()
                conn.send(("closed", w.frames_written))
                return
    except Exception as exc:  # a full disk, an I/O error: the recording stops, the treatment does not
        try:
            conn.send(("error", repr(exc)))
        except OSError:
            pass
    finally:
        try:
            f.close()
        except Exception:
            pass


class _H5Writer:
    """The HDF5 side of a recording (in the writer process): appends blocks of rows, events and frames."""

    def __init__(self, f, planes: list[str]):
        self.f = f
        self.planes = planes
        self.tables: dict[str, object] = {}
        self.frames_written = 0

    @staticmethod
    def _extend(d, values) -> None:
        """Append ``values`` (along the first axis) to dataset ``d``: one resize, one write."""
        n = d.shape[0]
        d.resize((n + len(values),) + d.shape[1:])
        d[n:] = values

    def rows(self, rows: list) -> None:
        if not rows:
            return
        f, tables = self.f, self.tables
        keys = list(rows[0][0].keys())
        if "cycles" not in tables:
            g = f.create_group("cycles")
            for k in keys:
                tables[f"cycles/{k}"] = g.create_dataset(k, shape=(0,), maxshape=(None,), dtype="f8", chunks=(1024,))
            tables["cycles"] = g
            tables["verdicts"] = f.create_dataset(
                "verdicts", shape=(0,), maxshape=(None,), dtype=_str_dtype(), chunks=(1024,)
            )
        for k in keys:
            self._extend(tables[f"cycles/{k}"], np.asarray([float(r[0][k]) for r in rows]))
        self._extend(tables["verdicts"], [r[1] for r in rows])

    def events(self, ev: list) -> None:
        if not ev:
            return
        if "events" not in self.tables:
            self.tables["events"] = self.f.create_dataset(
                "events", shape=(0,), maxshape=(None,), dtype=_str_dtype(), chunks=(256,)
            )
        self._extend(self.tables["events"], ev)

    def frames(self, batch: list) -> None:
        """The queued cycles' frames, one block per plane."""
        if not batch:
            return
        f, tables = self.f, self.tables
        for k, name in enumerate(self.planes):
            imgs = np.stack([images[k] for _, _, images in batch])
            if f"frames/{name}" not in tables:
                g = f.require_group("frames")
                h, w = imgs.shape[1:]
                tables[f"frames/{name}"] = g.create_dataset(
                    name, shape=(0, h, w), maxshape=(None, h, w), dtype="u1", chunks=(1, h, w), compression="lzf"
                )
                tables[f"frames/{name}_seq"] = g.create_dataset(
                    f"{name}_seq", shape=(0,), maxshape=(None,), dtype="i8", chunks=(1024,)
                )
                tables[f"frames/{name}_t"] = g.create_dataset(
                    f"{name}_t", shape=(0,), maxshape=(None,), dtype="f8", chunks=(1024,)
                )
            self._extend(tables[f"frames/{name}"], imgs)
            self._extend(tables[f"frames/{name}_seq"], np.asarray([seq for seq, _, _ in batch], dtype=np.int64))
            self._extend(tables[f"frames/{name}_t"], np.asarray([caps[k] for _, caps, _ in batch], dtype=float))
        self.frames_written += len(batch)


def _str_dtype():
    import h5py

    return h5py.string_dtype("utf-8")


def _f(x) -> float:
    if x is None:
        return float("nan")
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def read_session(path: str | Path) -> dict:
    """A session file as numpy arrays: {"cycles": {col: array}, "verdicts", "events", "planes",
    "frames_dropped", "config"} (frames stay in the file: :func:`frames_of`)."""
    import h5py

    with h5py.File(path, "r") as f:
        out = {
            "cycles": {k: f["cycles"][k][()] for k in f["cycles"]} if "cycles" in f else {},
            "verdicts": [v.decode() if isinstance(v, bytes) else v for v in f["verdicts"][()]]
            if "verdicts" in f
            else [],
            "events": [json.loads(e) for e in f["events"][()]] if "events" in f else [],
            "planes": json.loads(f.attrs["planes"]),
            "frames_dropped": f["frames_dropped"][()] if "frames_dropped" in f else np.zeros(0, int),
            "config": json.loads(f.attrs["config"]),
        }
    return out


def frames_of(path: str | Path, plane: str):
    """Iterate (index, t_s, image) of one plane's recorded frames (for replay)."""
    import h5py

    with h5py.File(path, "r") as f:
        if "frames" not in f or plane not in f["frames"]:
            raise KeyError(f"{path}: no frames of plane {plane!r}")
        d, dt = f["frames"][plane], f["frames"][f"{plane}_t"][()]
        for i in range(d.shape[0]):
            yield i, float(dt[i] - dt[0]), np.asarray(d[i])
