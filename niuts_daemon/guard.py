"""The guard: an off path in a process of its own, which no state of the daemon's process can hold up.

``niuts guard`` (``python -m niuts_daemon.guard``) is spawned by the service before the cycle
starts (:class:`niuts_daemon.guard_link.GuardLink`), not run as a unit of its own: the daemon
creates the channels, so there is nothing to pair up by name, and a guard always watches
exactly the daemon that made it. It runs at SCHED_FIFO above the daemon where the machine
allows it (systemd: ``LimitRTPRIO``), holds **its own** Modbus TCP connection to the output
module (a :class:`~drivers.power.tripline.TripLine`: the enable off encoded once, one
non-blocking send) and watches the daemon through channels that need nothing of the daemon's
interpreter to be seen going quiet:

* a **pipe** whose write end only the daemon holds: it reads end-of-file the moment the daemon's
  process dies, however it died (SIGKILL, OOM, a crash); a pidfd of the daemon says the same;
* the daemon's **state** in ``/proc/PID/stat``, read every ``poll_ms``: a stopped process (SIGSTOP,
  a debugger) is seen within one poll;
* a **heartbeat counter** in shared memory, advanced by the daemon's cycle watchdog thread while
  the cycle is alive: a counter that has not moved for ``guard_ms`` means that no Python code of
  the daemon runs (a C call holding the interpreter lock, a cycle that stopped).

On any of these, while it is *ready* (power may be on), it marks itself tripped in the shared
memory (the daemon's power writes check that flag before every write), sends the enable off, writes
the level 0 and reads both back. It reports every change as a JSON line on its status pipe. It is
ready again only after the daemon has acknowledged the trip (in the shared memory: the daemon then
latches the fault ``guard_tripped``) and its heartbeat is moving. It exits, after writing the safe
state, when the daemon is gone or on SIGTERM / SIGINT.

It imports the trip line and the output's configuration model only: nothing of tracking, the
servo or the cycle.

Shared memory (4096 bytes, little endian): byte 0 the guard's state (:class:`State`), u32 at 8 the
heartbeat counter (the daemon's), u32 at 16 the guard's trips, u32 at 24 the trips the daemon has
acknowledged.
"""

from __future__ import annotations

import argparse
import enum
import json
import mmap
import os
import select
import signal
import struct
import sys
import time

SHM_SIZE = 4096
OFF_STATE, OFF_BEAT, OFF_TRIPS, OFF_ACKED = 0, 8, 16, 24


class State(enum.IntEnum):
    """The guard's state, as byte 0 of the shared memory."""

    STARTING = 0
    CONNECTED = 1  # its line is up and the safe state written; no heartbeat yet
    READY = 2  # heartbeat moving: the daemon may turn power on
    TRIPPED = 3  # it turned power off; waiting for the daemon to acknowledge
    LINE_DOWN = 4  # its own connection to the module failed: power must stay off
    EXITED = 5


def read_u32(mm: mmap.mmap, offset: int) -> int:
    """One u32 field of the shared memory."""
    return struct.unpack_from("<I", mm, offset)[0]


def write_u32(mm: mmap.mmap, offset: int, value: int) -> None:
    """One u32 field of the shared memory (wraps at 2**32)."""
    struct.pack_into("<I", mm, offset, value & 0xFFFFFFFF)


def proc_state(stat: bytes) -> str:
    """The state letter of a ``/proc/PID/stat`` line (the command name may hold spaces and ')')."""
    end = stat.rfind(b")")
    if end < 0 or end + 2 >= len(stat):
        raise ValueError(f"not a /proc/PID/stat line: {stat[:60]!r}")
    return chr(stat[end + 2])


class _Terminate(Exception):
    """SIGTERM / SIGINT: write the safe state and exit."""


class Guard:
    """The guard's loop: one thread, no event loop. Construct, then :meth:`run`."""

    def __init__(
        self,
        output,
        pid: int,
        heartbeat_fd: int,
        status_fd: int,
        shm_fd: int,
        guard_ms: float = 30.0,
        poll_ms: float = 2.0,
        retry_s: float = 0.5,
        settle_s: float = 0.03,
    ):
        from drivers.power.tripline import TripLine

        self.line = TripLine(output, name="power:guard", settle_s=settle_s)
        self.pid = pid
        self.hb_fd = heartbeat_fd
        self.status_fd = status_fd
        self.mm = mmap.mmap(shm_fd, SHM_SIZE)
        os.close(shm_fd)
        self.guard_s = guard_ms / 1000.0
        self.poll_s = poll_ms / 1000.0
        self.retry_s = retry_s
        self.state = State.STARTING
        self.trips = 0
        self._beat = read_u32(self.mm, OFF_BEAT)
        self._t_beat: float | None = None  # when the counter last moved
        self._stopped = False  # the daemon was seen stopped (one trip per stop)
        self._line_fd: int | None = None

    # -- reporting ------------------------------------------------------------------------
    def _set(self, state: State, **info) -> None:
        self.mm[OFF_STATE] = int(state)
        if state is not self.state:
            self.state = state
            self._report(state.name.lower(), **info)

    def _report(self, event: str, **info) -> None:
        line = json.dumps({"event": event, "t": time.monotonic(), **info}) + "\n"
        try:
            os.write(self.status_fd, line.encode())
        except OSError:
            pass  # the daemon is gone or not reading: the off path does not depend on it

    # -- the off path ---------------------------------------------------------------------
    def _trip(self, why: str) -> None:
        """Power off now (the flag first, so that no daemon write follows), then confirmed."""
        self.mm[OFF_STATE] = int(State.TRIPPED)
        sent = self.line.trip(why)
        t_sent = time.monotonic()
        self.trips += 1
        write_u32(self.mm, OFF_TRIPS, self.trips)
        confirmed = sent and self.line.safe_off()
        self.state = State.TRIPPED
        self._report("tripped", why=why, t_sent=t_sent, confirmed=confirmed, trips=self.trips)
        if not confirmed:
            self._set(State.LINE_DOWN, why="the safe state could not be confirmed")

    def _connect(self) -> bool:
        try:
            self.line.connect()  # writes the safe state: power is off whenever the guard is not ready
        except Exception as exc:
            self._set(State.LINE_DOWN, why=str(exc))
            return False
        return True

    # -- watching -------------------------------------------------------------------------
    def _daemon_stopped(self, stat_fd: int) -> str | None:
        try:
            c = proc_state(os.pread(stat_fd, 512, 0))
        except (OSError, ValueError):
            return "gone"
        return c if c in "TtZX" else None

    def _line_lost(self) -> bool:
        """Its connection closed by the module (nothing is in flight between requests)."""
        s = self.line._sock
        if s is None:
            return True
        try:
            data = s.recv(4096, socket_flags())
        except BlockingIOError:
            return False
        except OSError:
            data = b""
        if not data:
            self.line.drop("the module closed the guard's connection")
            return True
        return False

    def run(self) -> int:
        """Watch until the daemon is gone or a signal ends it; the safe state is written on the way out."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, _raise_terminate)
        try:
            pidfd = os.pidfd_open(self.pid)
            stat_fd = os.open(f"/proc/{self.pid}/stat", os.O_RDONLY)
        except OSError:
            self._connect()
            self._report("exit", why="the daemon was gone before the guard started")
            return 1
        os.set_blocking(self.hb_fd, False)
        ep = select.epoll()
        ep.register(self.hb_fd, select.EPOLLIN | select.EPOLLHUP)
        ep.register(pidfd, select.EPOLLIN)
        why_exit = "?"
        t_retry = 0.0
        if self._connect():
            self._set(State.CONNECTED, sched=self.sched)
        try:
            while True:
                events = ep.poll(self.poll_s)
                now = time.monotonic()
                gone = self._drain(events, pidfd)
                if gone:
                    why_exit = gone
                    break
                beat = read_u32(self.mm, OFF_BEAT)
                if beat != self._beat:
                    self._beat, self._t_beat = beat, now
                stopped = self._daemon_stopped(stat_fd)
                if stopped == "gone":
                    why_exit = "the daemon's process is gone"
                    break
                if self.state is State.LINE_DOWN or self._line_lost():
                    if self.state is not State.LINE_DOWN:
                        self._set(State.LINE_DOWN, why="the module closed the guard's connection")
                    if now >= t_retry:
                        t_retry = now + self.retry_s
                        if self._connect():
                            self._set(State.CONNECTED)
                    continue
                fresh = self._t_beat is not None and now - self._t_beat <= self.guard_s
                if stopped and not self._stopped:
                    self._stopped = True
                    if self.state is State.READY:
                        self._trip(f"the daemon is stopped (state {stopped})")
                elif not stopped:
                    self._stopped = False
                if self.state is State.READY and not fresh:
                    self._trip(f"no heartbeat for {(now - (self._t_beat or now)) * 1e3:.0f} ms")
                elif self.state in (State.CONNECTED, State.TRIPPED) and fresh and not stopped:
                    if read_u32(self.mm, OFF_ACKED) == self.trips:  # every trip seen (and latched) by the daemon
                        self._set(State.READY)
        except _Terminate:
            why_exit = "signal"
        if self.state is State.READY:
            self._trip(f"guard exiting: {why_exit}")
        elif self.line.connected:
            self.line.safe_off()
        else:
            self._connect()
        self.mm[OFF_STATE] = int(State.EXITED)
        self._report("exit", why=why_exit)
        self.line.close(write_safe=False)
        return 0

    def _drain(self, events, pidfd: int) -> str | None:
        """Read the heartbeat pipe (nothing is ever written: only its end matters) and the
        pidfd; the reason the daemon is gone, or None."""
        for fd, _ev in events:
            if fd == pidfd:
                return "the daemon's process exited (pidfd)"
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                return f"heartbeat pipe: {exc}"
            if not data:
                return "the daemon's process exited (its pipe closed)"
        return None

    @property
    def sched(self) -> str:
        """This process's scheduling, for the report."""
        pol = os.sched_getscheduler(0)
        if pol == os.SCHED_FIFO:
            return f"fifo {os.sched_getparam(0).sched_priority}"
        return "other"


def socket_flags() -> int:
    """recv flags for a peek at the line between requests: do not block."""
    import socket

    return socket.MSG_DONTWAIT


def _raise_terminate(signum, frame) -> None:
    raise _Terminate()


def set_fifo(priority: int) -> str:
    """SCHED_FIFO at ``priority`` if the machine allows it (root, or RLIMIT_RTPRIO); what it got."""
    if priority <= 0:
        return "other"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"other (SCHED_FIFO {priority} refused: {exc})"
    return f"fifo {priority}"


def build_parser(sub=None) -> argparse.ArgumentParser:
    """``niuts guard`` (a subcommand of ``niuts``, or its own parser for ``python -m``)."""
    kw = {"help": "the guard process (spawned by the service; not run by hand)"} if sub is not None else {}
    ap = sub.add_parser("guard", **kw) if sub is not None else argparse.ArgumentParser(prog="niuts guard")
    ap.add_argument("--pid", type=int, required=True, help="the daemon's process id")
    ap.add_argument("--heartbeat-fd", type=int, required=True, help="read end of the daemon's pipe")
    ap.add_argument("--status-fd", type=int, required=True, help="write end of the status pipe")
    ap.add_argument("--shm-fd", type=int, required=True, help="the shared memory (memfd)")
    ap.add_argument("--output", required=True, help="the [hifu.output] section as JSON (Modbus TCP)")
    ap.add_argument("--guard-ms", type=float, default=30.0)
    ap.add_argument("--poll-ms", type=float, default=2.0)
    ap.add_argument("--priority", type=int, default=70, help="SCHED_FIFO priority (0: normal scheduling)")
    ap.add_argument("--settle-ms", type=float, default=30.0)
    ap.set_defaults(func=run_args)
    return ap


def run_args(args: argparse.Namespace) -> int:
    """Run the guard from parsed arguments."""
    sched = set_fifo(args.priority)  # first: the connection and every later step run at it
    from niuts_daemon import logs
    from niuts_daemon.config import ModbusPowerBackend

    logs.configure("json", "error")
    out = ModbusPowerBackend.model_validate_json(args.output)
    g = Guard(
        out,
        args.pid,
        args.heartbeat_fd,
        args.status_fd,
        args.shm_fd,
        guard_ms=args.guard_ms,
        poll_ms=args.poll_ms,
        settle_s=args.settle_ms / 1000.0,
    )
    g._report("started", sched=sched, pid=os.getpid())
    return g.run()


def main(argv: list[str] | None = None) -> int:
    """``python -m niuts_daemon.guard ...``"""
    return run_args(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
