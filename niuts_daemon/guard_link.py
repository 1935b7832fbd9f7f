"""The daemon's side of the guard process (``niuts_daemon/guard.py``): spawn it, feed it, heed it.

:class:`GuardLink` creates the channels, spawns ``python -m niuts_daemon.guard`` before the
cycle starts and waits until the guard holds its own connection to the output module with the
safe state written (start-up fails otherwise). Then:

* :meth:`feed` advances the heartbeat counter in the shared memory while the cycle is alive;
  it runs as one of the cycle watchdog thread's checks (every 2 ms), so the counter stops when
  no Python code of this process runs (frozen, killed, a C call holding the interpreter lock)
  or when the cycle stops publishing;
* :attr:`ready` is what the power write checks before every write, and what arming needs: the
  guard alive and reporting ready, read from the shared memory with no system call;
* its status lines are read on the event loop: a trip calls ``on_trip`` (the service latches
  ``guard_tripped``), after which the trip is acknowledged in the shared memory; the guard is
  ready again once the heartbeat moves. A guard that exits or goes silent is not ready.

The heartbeat pipe's write end is held by this process only (close-on-exec, never written):
when this process dies, the guard reads end-of-file.
"""

from __future__ import annotations

import asyncio
import json
import mmap
import os
import subprocess
import sys
import time
from collections.abc import Callable

import structlog

from niuts_daemon.errors import DeviceError
from niuts_daemon.guard import OFF_ACKED, OFF_BEAT, OFF_STATE, OFF_TRIPS, SHM_SIZE, State, read_u32, write_u32

log = structlog.get_logger("guard")


class GuardLink:
    """One guard process, for this daemon's output module (Modbus TCP)."""

    def __init__(
        self,
        output,
        guard_cfg,
        alive: Callable[[], float | None],
        alive_limit_s: float,
        on_trip: Callable[[str], None],
        settle_s: float = 0.03,
    ):
        self.output = output
        self.cfg = guard_cfg
        self.alive = alive
        self.alive_limit_s = alive_limit_s
        self.on_trip = on_trip
        self.settle_s = settle_s
        self.proc: subprocess.Popen | None = None
        self.mm: mmap.mmap | None = None
        self._hb_w: int | None = None
        self._st_r: int | None = None
        self._buf = b""
        self._beat = 0
        self.alive_guard = False
        self.events: list[dict] = []  # every status line, for status and the benchmarks
        self.sched: str | None = None
        self._connected: asyncio.Future | None = None
        self.last_line_error: str | None = None

    @property
    def ready(self) -> bool:
        """The guard runs and reports ready: power may be on (one byte of shared memory)."""
        mm = self.mm
        return self.alive_guard and mm is not None and mm[OFF_STATE] == State.READY

    @property
    def state(self) -> str:
        """The guard's state, by name."""
        if self.mm is None or not self.alive_guard:
            return "gone"
        try:
            return State(self.mm[OFF_STATE]).name.lower()
        except ValueError:
            return "?"

    def feed(self, now: float) -> None:
        """A heartbeat while the cycle is alive (a cycle watchdog check: returns no reason)."""
        t = self.alive()
        mm = self.mm
        if mm is not None and t is not None and now - t <= self.alive_limit_s:
            self._beat = (self._beat + 1) & 0xFFFFFFFF
            write_u32(mm, OFF_BEAT, self._beat)
        return None

    async def start(self) -> None:
        """Spawn the guard and wait until it holds its line with the safe state written (DeviceError)."""
        memfd = os.memfd_create("niuts-guard", os.MFD_CLOEXEC)
        os.ftruncate(memfd, SHM_SIZE)
        self.mm = mmap.mmap(memfd, SHM_SIZE)
        hb_r, self._hb_w = os.pipe()  # both close-on-exec: no other child of this process holds them
        self._st_r, st_w = os.pipe()
        c = self.cfg
        cmd = [
            sys.executable,
            "-m",
            "niuts_daemon.guard",
            "--pid",
            str(os.getpid()),
            "--heartbeat-fd",
            str(hb_r),
            "--status-fd",
            str(st_w),
            "--shm-fd",
            str(memfd),
            "--output",
            self.output.model_dump_json(),
            "--guard-ms",
            str(c.guard_ms),
            "--poll-ms",
            str(c.poll_ms),
            "--priority",
            str(c.priority),
            "--settle-ms",
            str(self.settle_s * 1000.0),
        ]
        try:
            # its own session: a Ctrl-C on the daemon's terminal reaches the daemon, whose
            # orderly stop then ends the guard (end-of-file on its pipe)
            self.proc = subprocess.Popen(cmd, pass_fds=(hb_r, st_w, memfd), start_new_session=True)
        finally:
            for fd in (hb_r, st_w, memfd):
                os.close(fd)
        self.alive_guard = True
        loop = asyncio.get_running_loop()
        self._connected = loop.create_future()
        os.set_blocking(self._st_r, False)
        loop.add_reader(self._st_r, self._on_status)
        try:
            async with asyncio.timeout(c.start_timeout_s):
                await self._connected
        except TimeoutError:
            await self.close()
            why = f" (last: {self.last_line_error})" if self.last_line_error else ""
            raise DeviceError(
                "guard", f"the guard did not connect to the output within {c.start_timeout_s:g} s{why}"
            ) from None
        except DeviceError:
            await self.close()
            raise
        log.info("guard_connected", pid=self.proc.pid, sched=self.sched, guard_ms=c.guard_ms)

    def _on_status(self) -> None:
        if self._st_r is None:  # the reader is removed before the pipe is closed
            raise RuntimeError("guard status reader called after its pipe was closed")
        try:
            data = os.read(self._st_r, 65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._gone("the guard process exited")
            return
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        for raw in lines:
            try:
                ev = json.loads(raw)
            except json.JSONDecodeError:
                log.error("guard_garbled_status", line=raw[:200])
                continue
            self._event(ev)

    def _event(self, ev: dict) -> None:
        self.events.append(ev)
        kind = ev.get("event")
        fut = self._connected
        if kind == "started":
            self.sched = ev.get("sched")
        elif kind == "connected" and fut is not None and not fut.done():
            fut.set_result(True)
        elif kind == "line_down":  # at start-up it tries again until start_timeout_s
            log.error("guard_line_down", why=ev.get("why"))
            self.last_line_error = ev.get("why")
        elif kind == "tripped":
            log.error("guard_tripped", why=ev.get("why"), confirmed=ev.get("confirmed"))
            try:
                self.on_trip(str(ev.get("why")))
            finally:  # latched (or the service is going): the guard may be ready again with the heartbeat
                if self.mm is not None:
                    write_u32(self.mm, OFF_ACKED, int(ev.get("trips", read_u32(self.mm, OFF_TRIPS))))
        elif kind == "ready":
            log.warning("guard_ready")
        elif kind == "exit":
            self._gone(f"the guard exited: {ev.get('why')}")

    def _gone(self, why: str) -> None:
        if self.alive_guard:
            log.error("guard_gone", why=why)
        self.alive_guard = False
        fut = self._connected
        if fut is not None and not fut.done():
            fut.set_exception(DeviceError("guard", why))
        if self._st_r is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._st_r)
            except RuntimeError:
                pass

    async def close(self) -> None:
        """End the guard: close its pipe (it writes the safe state and exits), then reap it.
        Its last lines are kept in :attr:`events`, not acted on: this is no fault."""
        self.alive_guard = False
        if self._st_r is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._st_r)
            except RuntimeError:
                pass
        if self._hb_w is not None:
            os.close(self._hb_w)
            self._hb_w = None
        if self.proc is not None:
            t_end = time.monotonic() + 3.0
            while self.proc.poll() is None and time.monotonic() < t_end:
                await asyncio.sleep(0.01)
            if self.proc.poll() is None:
                log.error("guard_did_not_exit", pid=self.proc.pid)
                self.proc.kill()
                self.proc.wait()
        if self._st_r is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._st_r)
            except RuntimeError:
                pass
            try:  # the last lines (its exit) before the pipe goes
                data = os.read(self._st_r, 65536)
                for raw in (self._buf + data).split(b"\n"):
                    if raw.strip():
                        self.events.append(json.loads(raw))
            except (OSError, json.JSONDecodeError):
                pass
            os.close(self._st_r)
            self._st_r = None
        if self.mm is not None:
            self.mm.close()
            self.mm = None
