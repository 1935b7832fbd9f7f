"""The daemon's side of the simulated room: starts the room process and multiplexes its socket.

One :class:`RoomLink` is shared by every ``sim`` backend of a daemon (through
:class:`drivers.registry.DeviceContext`). Frames are handed to the plane's subscriber as they
arrive; status and replies are kept for the axis and power backends. When the room process
dies or the socket breaks, every subscriber is told, so the cycle sees a fault at once.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import structlog

from drivers.errors import DeviceNotConnected, DeviceTimeout
from drivers.lifecycle import stop_task
from drivers.roomlink.wire import FrameMsg, WireError, encode_json, read_message

log = structlog.get_logger("simroom")


class RoomLink:
    """Connection to one simulated room process.

    ``config_json`` is what the room is started with (the daemon's configuration as JSON; the
    room validates it with its own models); ``startup_timeout_s`` bounds the wait for its first
    status message.
    """

    def __init__(self, config_json: str, startup_timeout_s: float = 20.0):
        self.config_json = config_json
        self.startup_timeout_s = startup_timeout_s
        self._proc: subprocess.Popen | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task | None = None
        self._frame_subs: dict[int, Callable[[FrameMsg, float], None]] = {}
        self._lost_subs: list[Callable[[str], None]] = []
        self._pending: dict[int, asyncio.Future] = {}
        self._ids = itertools.count(1)
        self.status: dict = {}
        self.lost_reason: str | None = None
        self._first: asyncio.Future | None = None

    @property
    def connected(self) -> bool:
        """The room is up and its socket open."""
        return self._writer is not None and self.lost_reason is None

    async def start(self) -> None:
        """Spawn the room and wait for its first status message."""
        if self._proc is not None:
            return
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        env = dict(os.environ)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "simroom.room", "--fd", str(theirs.fileno())],
            stdin=subprocess.PIPE,
            pass_fds=[theirs.fileno()],
            env=env,
        )
        theirs.close()
        assert self._proc.stdin is not None
        self._proc.stdin.write(self.config_json.encode())
        self._proc.stdin.close()
        self._reader, self._writer = await asyncio.open_unix_connection(sock=ours, limit=4 * 1024 * 1024)
        first = self._first = asyncio.get_running_loop().create_future()
        self._task = asyncio.create_task(self._read_loop(first), name="simroom-reader")
        try:
            await asyncio.wait_for(first, timeout=self.startup_timeout_s)
        except TimeoutError as exc:
            await self.close()
            raise DeviceTimeout("simroom", "the simulated room sent no status at start-up") from exc

    def subscribe_frames(self, plane: int, cb: Callable[[FrameMsg, float], None]) -> None:
        """Have ``cb(frame, t_received)`` called with every frame of plane number ``plane``."""
        self._frame_subs[plane] = cb

    def on_lost(self, cb: Callable[[str], None]) -> None:
        """Have ``cb(reason)`` called when the room process dies or its socket breaks."""
        self._lost_subs.append(cb)

    async def _read_loop(self, first: asyncio.Future) -> None:
        assert self._reader is not None
        try:
            while True:
                kind, obj = await read_message(self._reader)
                now = time.monotonic()
                if isinstance(obj, FrameMsg):  # kind "F": every other kind is a JSON object
                    cb = self._frame_subs.get(obj.plane)
                    if cb is not None:
                        cb(obj, now)
                elif kind == "S":
                    self.status = obj
                    if not first.done():
                        first.set_result(None)
                elif kind == "R":
                    rid = obj.get("id")  # the id of our request; a reply without one answers none
                    fut = self._pending.pop(rid, None) if isinstance(rid, int) else None
                    if fut is not None and not fut.done():
                        fut.set_result(obj)
        except asyncio.CancelledError:
            raise
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            self._lost("the simulated room closed its socket")
        except WireError as exc:
            self._lost(f"the simulated room sent garbage: {exc}")

    def _lost(self, why: str) -> None:
        if self.lost_reason is None:
            self.lost_reason = why
            log.error("simroom_lost", reason=why)
        if self._first is not None and not self._first.done():
            self._first.set_exception(DeviceNotConnected("simroom", why))
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(DeviceNotConnected("simroom", why))
        self._pending.clear()
        for cb in self._lost_subs:
            cb(why)

    def send(self, cmd: dict) -> None:
        """Send a command without waiting (buffered by the transport)."""
        if not self.connected:
            raise DeviceNotConnected("simroom", self.lost_reason or "not started")
        assert self._writer is not None
        self._writer.write(encode_json(b"C", cmd))

    async def request(self, cmd: dict, timeout: float) -> dict:
        """Send a command and wait for the room's reply."""
        rid = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._pending[rid] = fut
        try:
            self.send({**cmd, "id": rid})
            return await asyncio.wait_for(fut, timeout)
        except TimeoutError as exc:
            raise DeviceTimeout("simroom", f"no reply to {cmd.get('op')} within {timeout * 1e3:.0f} ms") from exc
        finally:
            self._pending.pop(rid, None)

    async def close(self) -> None:
        """Stop the room process and the reader. Safe to repeat."""
        await stop_task(self._task)
        self._task = None
        if self._writer is not None:
            self._writer.close()
            try:
                await self._writer.wait_closed()
            except (ConnectionError, OSError):
                pass
            self._writer = None
        if self._proc is not None:
            proc, self._proc = self._proc, None
            # it exits on the socket's EOF; if not, terminate, then kill (all within ~2 s)
            if not await _wait_exit(proc, 1.0):
                proc.terminate()
                if not await _wait_exit(proc, 0.5):
                    proc.kill()
                    await _wait_exit(proc, 0.5)
        self.lost_reason = self.lost_reason or "closed"


async def _wait_exit(proc: subprocess.Popen, timeout: float) -> bool:
    """Wait for a child to exit without blocking the loop or starting a thread."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None:
        if time.monotonic() > deadline:
            return False
        await asyncio.sleep(0.01)
    return True
