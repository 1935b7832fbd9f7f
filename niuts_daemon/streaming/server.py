"""The OpenIGTLink server process: polls the live board, packs the newest snapshot and sends it
to every connected client (3D Slicer's OpenIGTLinkIF, PLUS tools, pyigtl).

It drops rather than queues: a client whose socket still holds more than :data:`MAX_BACKLOG`
unsent bytes gets no new snapshot until it has caught up (counted per client), and a snapshot
that came while the previous one was being packed is simply replaced by the next. It never
talks back to the daemon: what clients send (Slicer's GET_/STT_ queries) is read and ignored.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys

import structlog

from niuts_daemon.parent_watch import stop_at_end_of_stdin
from niuts_daemon.snapshot import Board
from niuts_daemon.streaming.messages import messages_of, pack

log = structlog.get_logger("streaming")

MAX_BACKLOG = 4 * 1024 * 1024  # bytes unsent to one client: past this, its snapshots are dropped
POLL_S = 0.005


class Client:
    """One connected client and its drop count."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader = reader
        self.writer = writer
        self.sent = 0
        self.dropped = 0
        self.peer = writer.get_extra_info("peername")

    def offer(self, data: bytes) -> None:
        """Send one snapshot's messages, or drop them when the client has not caught up."""
        if self.writer.transport.get_write_buffer_size() > MAX_BACKLOG:
            self.dropped += 1
            return
        self.writer.write(data)
        self.sent += 1


class IgtlServer:
    """Serve the board's snapshots to every OpenIGTLink client."""

    def __init__(self, board: Board, host: str, port: int):
        self.board = board
        self.host = host
        self.port = port
        self.clients: set[Client] = set()
        self.server: asyncio.AbstractServer | None = None

    async def start(self) -> int:
        """Listen; returns the port (useful with port 0)."""
        self.server = await asyncio.start_server(self._on_client, self.host, self.port)
        self.port = self.server.sockets[0].getsockname()[1]
        return self.port

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        c = Client(reader, writer)
        self.clients.add(c)
        log.info("igtl_client_connected", peer=c.peer)
        try:
            while await reader.read(65536):  # queries are ignored: this server only publishes
                pass
        except (ConnectionError, OSError):
            pass
        finally:
            self.clients.discard(c)
            writer.close()
            log.info("igtl_client_gone", peer=c.peer, sent=c.sent, dropped=c.dropped)

    async def run(self, stop: asyncio.Event) -> None:
        """Until ``stop``: whenever the board has a new snapshot and someone listens, send it."""
        while not stop.is_set():
            await asyncio.sleep(POLL_S)
            if not self.clients:
                continue
            snap = self.board.read()
            if snap is None:
                continue
            data = pack(messages_of(*snap))
            for c in list(self.clients):
                try:
                    c.offer(data)
                except (ConnectionError, OSError, RuntimeError):
                    self.clients.discard(c)

    async def close(self) -> None:
        """Close every client and the listening socket."""
        for c in list(self.clients):
            c.writer.close()
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()


async def serve(board_path: str, host: str, port: int) -> int:
    """Run the server until SIGTERM / SIGINT."""
    board = Board(board_path)
    srv = IgtlServer(board, host, port)
    try:
        bound = await srv.start()
    except OSError as exc:
        print(f"niuts streaming: cannot listen on {host}:{port}: {exc}", file=sys.stderr)
        return 1
    log.warning("igtl_server_listening", host=host, port=bound)
    print(f"listening {host} {bound}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for s in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(s, stop.set)
    try:
        await srv.run(stop)
    finally:
        await srv.close()
        board.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """The process's command line (the service starts it)."""
    ap = argparse.ArgumentParser(prog="python -m niuts_daemon.streaming", description=__doc__)
    ap.add_argument("--board", required=True, help="the live board file the service publishes")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=18944)
    ap.add_argument("--exit-with-parent", action="store_true", help="stop when stdin closes (the service is gone)")
    args = ap.parse_args(argv)
    os.nice(10)  # a view takes what the cycle leaves (here, not in a preexec_fn: the daemon has threads)
    from niuts_daemon import logs

    logs.configure("json", "warning")
    if args.exit_with_parent:
        stop_at_end_of_stdin()
    return asyncio.run(serve(args.board, args.host, args.port))


__all__ = ["IgtlServer", "main", "serve"]
