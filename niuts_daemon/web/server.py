"""The live page's server process: read-only HTTP on localhost (or a Unix socket behind the
operators' group) over the live board.

It can never command anything: it holds the board's file read-only and nothing else of the
daemon (no control socket, no device), and it answers GET and HEAD only; every other method is
405. STOP stays on the control socket (``niuts ctl stop``) and on the hardware.

    GET /                 the page (both planes, the tracked box and the focus, correlation and
                          servo error over the last 30 s, power, mode, faults)
    GET /snapshot.json    the newest snapshot, and ``history``: t, per-plane correlation and
                          servo error of the last 30 s
    GET /plane/N.png      plane N's newest image (PNG)
"""

from __future__ import annotations

import argparse
import collections
import grp
import http.server
import json
import os
import signal
import socketserver
import sys
import threading
import time
from importlib import resources

import cv2

from niuts_daemon.parent_watch import stop_at_end_of_stdin
from niuts_daemon.snapshot import Board

HISTORY_S = 30.0
POLL_S = 0.01


class Live:
    """The newest snapshot, its PNGs and the last 30 s of numbers, kept by a polling thread."""

    def __init__(self, board: Board):
        self.board = board
        self.lock = threading.Lock()
        self.meta: dict | None = None
        self.images: list = []
        self.png: dict[int, tuple[int, bytes]] = {}  # plane -> (seq, png), encoded on demand
        self.history: collections.deque = collections.deque()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._poll, name="live-board", daemon=True)

    def _poll(self) -> None:
        while not self.stop.wait(POLL_S):
            snap = self.board.read()
            if snap is None:
                continue
            meta, images = snap
            row = {
                "t": meta.get("t"),
                "seq": meta.get("seq"),
                "servo_error_mm": meta.get("servo_error_mm"),
                "correlation": [p.get("correlation") for p in meta.get("planes", [])],
            }
            with self.lock:
                self.meta, self.images = meta, images
                self.history.append(row)
                while self.history and row["t"] is not None and row["t"] - self.history[0]["t"] > HISTORY_S:
                    self.history.popleft()

    def snapshot(self) -> dict:
        """The newest snapshot with its history (the page's one request)."""
        with self.lock:
            if self.meta is None:
                return {"seq": None, "waiting": "no cycle yet"}
            return {**self.meta, "history": list(self.history)}

    def plane_png(self, i: int) -> tuple[int, bytes] | None:
        """Plane i's newest image as (seq, PNG bytes), or None."""
        with self.lock:
            if self.meta is None or i >= len(self.images) or self.images[i] is None:
                return None
            seq, img = self.meta["seq"], self.images[i]
            cached = self.png.get(i)
            if cached is not None and cached[0] == seq:
                return cached
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            return None
        with self.lock:
            self.png[i] = (seq, buf.tobytes())
        return seq, buf.tobytes()


def _page() -> bytes:
    return resources.files("niuts_daemon.web").joinpath("page.html").read_bytes()


class Handler(http.server.BaseHTTPRequestHandler):
    """GET and HEAD only: the page, the snapshot, the planes' images."""

    live: Live
    server_version = "niuts-live"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's signature
        pass  # a request per 200 ms per viewer: not for the journal

    def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header(
            "Content-Security-Policy",
            "default-src 'self'; script-src 'unsafe-inline' 'self'; style-src 'unsafe-inline'",
        )
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            try:
                self.wfile.write(body)
            except (BrokenPipeError, ConnectionResetError):  # the viewer went away mid-answer
                self.close_connection = True

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        """The three read-only resources; anything else is 404."""
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            return self._send(200, _page(), "text/html; charset=utf-8")
        if path == "/snapshot.json":
            return self._send(200, json.dumps(self.live.snapshot()).encode(), "application/json")
        if path.startswith("/plane/") and path.endswith(".png"):
            try:
                i = int(path[len("/plane/") : -len(".png")])
            except ValueError:
                i = -1
            got = self.live.plane_png(i) if i >= 0 else None
            if got is None:
                return self._send(404, b"no such plane image", "text/plain")
            return self._send(200, got[1], "image/png", {"X-Snapshot-Seq": str(got[0])})
        return self._send(404, b"not found", "text/plain")

    do_HEAD = do_GET  # noqa: N815

    def _read_only(self) -> None:
        self._send(
            405, b"read-only: this page commands nothing (STOP: niuts ctl stop)", "text/plain", {"Allow": "GET, HEAD"}
        )

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _read_only  # noqa: N815


class TcpServer(http.server.ThreadingHTTPServer):
    """HTTP on TCP; request threads do not outlive the process."""

    daemon_threads = True


class UnixServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    """HTTP on a Unix socket (behind a proxy, its group the operators')."""

    daemon_threads = True

    def get_request(self):
        """A Unix peer has no address; the handler wants a (host, port) pair."""
        conn, _ = super().get_request()
        return conn, ("unix", 0)


def make_server(live: Live, host: str, port: int, socket_path: str | None = None, group: str | None = None):
    """The HTTP server over ``live`` (TCP, or a Unix socket mode 0660 with ``group``)."""
    handler = type("LiveHandler", (Handler,), {"live": live})
    if socket_path:
        if os.path.exists(socket_path):
            os.unlink(socket_path)
        srv = UnixServer(socket_path, handler)
        os.chmod(socket_path, 0o660)
        if group:
            os.chown(socket_path, -1, grp.getgrnam(group).gr_gid)
        return srv
    return TcpServer((host, port), handler)


def main(argv: list[str] | None = None) -> int:
    """The process's command line (the service starts it)."""
    ap = argparse.ArgumentParser(prog="python -m niuts_daemon.web", description=__doc__)
    ap.add_argument("--board", required=True)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8944)
    ap.add_argument("--socket", default=None)
    ap.add_argument("--group", default=None)
    ap.add_argument("--exit-with-parent", action="store_true", help="stop when stdin closes (the service is gone)")
    args = ap.parse_args(argv)
    os.nice(10)  # a view takes what the cycle leaves (here, not in a preexec_fn: the daemon has threads)
    cv2.setNumThreads(1)  # a PNG now and then: one core at most, never both
    live = Live(Board(args.board))
    try:
        srv = make_server(live, args.host, args.port, args.socket or None, args.group or None)
    except (OSError, KeyError) as exc:
        print(f"niuts web: cannot serve on {args.socket or f'{args.host}:{args.port}'}: {exc}", file=sys.stderr)
        return 1
    live.thread.start()
    where = args.socket or "http://{}:{}/".format(*srv.server_address[:2])
    print(json.dumps({"event": "live_page", "url": where, "t": time.time()}), flush=True)
    signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=srv.shutdown, daemon=True).start())
    if args.exit_with_parent:
        stop_at_end_of_stdin()
    try:
        srv.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        live.stop.set()
        srv.server_close()
        if args.socket and os.path.exists(args.socket):
            os.unlink(args.socket)
    return 0


__all__ = ["Live", "make_server", "main"]
