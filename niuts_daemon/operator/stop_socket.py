"""The STOP socket: a second Unix socket that takes only STOP, served by a thread of its own.

The control socket's STOP is carried out by the event loop, which the cycle shares: a STOP
sent while the loop runs a stage (tracking both planes, a failing record write) waits for it
(``bench/safety.py`` measured 4-12 ms p99 from the line's send to the module's off, against a
5 ms goal). This socket's thread blocks in ``select`` with no event loop, and on a STOP line it
sends the enable off through the trip line itself (one non-blocking send, as the cycle watchdog
does) before it asks the loop to disarm, record and answer. So the off does not depend on the
loop being free, or alive: a loop that does not confirm within ``CONFIRM_S`` is answered with
an error saying the enable off went out and the daemon did not confirm the stop (the cycle
watchdog latches ``cycle_silent`` then).

* The same protocol as the control socket (``requests.py``), one request per line; anything
  but ``stop`` is answered ``stop_only``, a malformed line with the parser's error.
* Who may connect at all is the socket file's mode and group (the control socket's); STOP is
  open to anyone who may connect, as on the control socket. Each STOP names its peer.
* It cannot be exhausted: a connection that sends nothing for ``idle_s`` is closed, and when
  ``max_conns`` are open the oldest is closed to let a new one in.
* ``niuts ctl stop`` uses this socket when it exists (the control socket otherwise). It is
  ``control-stop.sock`` beside ``control.sock`` (``/run/niuts/control-stop.sock`` installed).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import queue
import selectors
import socket
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import structlog

from niuts_daemon.operator import requests as P

log = structlog.get_logger("control")

#: how long the STOP's answer waits for the event loop to confirm the mode change, s
CONFIRM_S = 2.0


def stop_socket_path(control_path: Path) -> Path:
    """The STOP socket beside a control socket: ``control.sock`` -> ``control-stop.sock``."""
    return control_path.with_name(f"{control_path.stem}-stop{control_path.suffix}")


class _Conn:
    __slots__ = ("sock", "buf", "last", "who")

    def __init__(self, sock: socket.socket, who: str):
        self.sock, self.buf, self.last, self.who = sock, b"", time.monotonic(), who


class StopSocket:
    """Listen on ``path`` in a thread; on a STOP line call ``off_now(reason)`` in that thread,
    then ``confirm(who)`` (a coroutine function) on ``loop``, and answer with its result."""

    def __init__(
        self,
        path: Path,
        off_now: Callable[[str], None],
        confirm: Callable[[str], Coroutine[Any, Any, dict]],
        loop,
        *,
        max_request_bytes: int = 16384,
        idle_s: float = 60.0,
        max_conns: int = 32,
        peer_name: Callable[[socket.socket], str] | None = None,
    ):
        self.path = path
        self._off_now, self._confirm, self._loop = off_now, confirm, loop
        self.max_request_bytes, self.idle_s, self.max_conns = max_request_bytes, idle_s, max_conns
        self._peer_name = peer_name or (lambda s: "unknown")
        self._listener: socket.socket | None = None
        self._sel = selectors.DefaultSelector()
        self._conns: dict[socket.socket, _Conn] = {}
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closing = False
        self.stops = 0  # STOPs taken, for tests and status

    def listen(self, mode: int, gid: int | None) -> None:
        """Bind (replacing a stale socket file), set mode and group; OSError when any fails."""
        if self.path.exists() or self.path.is_symlink():
            if not self.path.is_socket():
                raise OSError(f"{self.path} exists and is not a socket: not replacing it")
            self.path.unlink()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o177)  # never world-accessible, not even for a moment
        try:
            s.bind(str(self.path))
        except OSError:
            s.close()
            raise
        finally:
            os.umask(old)
        try:
            os.chmod(self.path, mode)
            if gid is not None:
                os.chown(self.path, -1, gid)
            s.listen(16)
            s.setblocking(False)
        except OSError as exc:
            s.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            raise OSError(f"STOP socket {self.path}: cannot set its mode or group: {exc}") from None
        self._listener = s
        self._sel.register(s, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")

    def start(self) -> None:
        """Serve in the thread ``stop-socket``."""
        self._thread = threading.Thread(target=self._run, name="stop-socket", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread, close every connection and remove the socket file."""
        self._closing = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for c in list(self._conns):
            self._drop(c)
        if self._listener is not None:
            self._listener.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
        with contextlib.suppress(OSError):
            self._sel.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    # -- the thread ------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._closing:
            try:
                events = self._sel.select(timeout=min(1.0, self.idle_s))
            except (OSError, ValueError):
                return
            for key, _ in events:
                try:
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        os.read(self._wake_r, 4096)
                        self._flush()
                    else:
                        self._readable(key.fileobj)  # type: ignore[arg-type]
                except Exception as exc:  # one bad connection never ends the thread
                    log.error("stop_socket_error", error=repr(exc))
                    if key.data not in ("listen", "wake"):
                        self._drop(key.fileobj)  # type: ignore[arg-type]
            now = time.monotonic()
            for s, c in list(self._conns.items()):
                if now - c.last > self.idle_s:
                    self._drop(s)

    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                s, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            if len(self._conns) >= self.max_conns:  # the oldest goes: a new STOP always gets in
                oldest = min(self._conns.items(), key=lambda kv: kv[1].last)[0]
                self._drop(oldest)
            s.setblocking(False)
            try:
                who = self._peer_name(s)
            except OSError:
                who = "unknown"
            self._conns[s] = _Conn(s, who)
            self._sel.register(s, selectors.EVENT_READ, "conn")

    def _readable(self, s: socket.socket) -> None:
        c = self._conns.get(s)
        if c is None:
            return
        try:
            data = s.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(s)
            return
        c.last = time.monotonic()
        c.buf += data
        while b"\n" in c.buf:
            line, c.buf = c.buf.split(b"\n", 1)
            if line.strip():
                self._line(c, line)
        if len(c.buf) > self.max_request_bytes:
            self._send(c, P.reply_error(None, "too_large", f"request over {self.max_request_bytes} bytes: closing"))
            self._drop(s)

    def _line(self, c: _Conn, line: bytes) -> None:
        try:
            req = P.parse_request(line, self.max_request_bytes)
        except P.RequestError as exc:
            self._send(c, P.reply_error(exc.id, exc.code, exc.message))
            return
        if req.cmd != "stop":
            self._send(c, P.reply_error(req.id, "stop_only", f"{req.cmd}: this socket takes only stop"))
            return
        try:
            self._off_now(f"stop by {c.who}")  # first, in this thread: no event loop in the way
        except Exception as exc:
            log.error("stop_socket_off_failed", error=repr(exc))
        self.stops += 1
        rid = req.id
        answered = threading.Event()

        def answer(data: bytes) -> None:  # from any thread, once: the socket is this thread's
            if not answered.is_set():
                answered.set()
                self._post(c, data)

        try:
            fut: Future[dict] = asyncio.run_coroutine_threadsafe(self._confirm(c.who), self._loop)
        except RuntimeError:  # the loop is closed
            answer(P.reply_error(rid, "not_confirmed", "enable off sent; the daemon's loop is gone"))
            return

        def done(f) -> None:
            try:
                answer(P.reply_ok(rid, f.result()))
            except Exception as exc:
                answer(P.reply_error(rid, "stop_failed", f"enable off sent; then: {exc!r}"[:300]))

        fut.add_done_callback(done)
        why = f"enable off sent; the daemon did not confirm the stop within {CONFIRM_S:g} s"
        timer = threading.Timer(CONFIRM_S, answer, args=(P.reply_error(rid, "not_confirmed", why),))
        timer.daemon = True
        timer.start()

    def _post(self, c: _Conn, data: bytes) -> None:
        self._outbox.put((c, data))
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _flush(self) -> None:
        while True:
            try:
                c, data = self._outbox.get_nowait()
            except queue.Empty:
                return
            self._send(c, data)

    def _send(self, c: _Conn, data: bytes) -> None:
        """In this thread, never blocking: a reply is small, a client that does not read loses it."""
        if c.sock not in self._conns:
            return
        try:
            c.sock.send(data)
        except OSError:
            self._drop(c.sock)

    def _drop(self, s: socket.socket) -> None:
        self._conns.pop(s, None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.unregister(s)
        with contextlib.suppress(OSError):
            s.close()
