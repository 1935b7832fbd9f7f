"""The control socket: a Unix stream socket speaking newline-delimited JSON (``protocol.py``).

* The socket file gets the configured mode (0660) and group: who may connect at all.
* Every connection's peer credentials (SO_PEERCRED: pid, uid, gid, and the peer's groups from
  /proc) are read when it connects and logged. Commands that change what the robot or the
  HIFU does (``protocol.OPERATOR_ONLY``) are refused unless the peer is an operator by the
  config (``control.operator_users`` / ``operator_groups``, and the service's own user when
  ``allow_service_user``). Status, watch and STOP are open to anyone who may connect.
* Requests are size-limited (a longer line is refused and the connection closed) and
  rate-limited per connection (a token bucket; STOP is never limited). A malformed or
  unknown request gets an error reply naming what is wrong and changes nothing.
* STOP is carried out in the connection's reader the moment its line is parsed, before
  anything queued runs; it also drops every queued command (their requesters are told).
* **STOP always gets through.** A connection that sends nothing for ``idle_timeout_s`` (and
  watches nothing) is closed, and a connection beyond ``max_clients`` is not turned away: it
  may send one line within ``stop_only_timeout_s``, and only a STOP is carried out (anything
  else is answered ``busy``). So idle or slow clients cannot keep the STOP out. STOP itself
  never raises: the trip line goes first, then the mode, then the record.
  Other state-changing commands run one at a time, in arrival order, from one queue.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import os
import pwd
import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import structlog

from niuts_daemon.config import ControlConfig
from niuts_daemon.operations import Refused, read_planning_scan
from niuts_daemon.operator import requests as P
from niuts_daemon.operator.stop_socket import StopSocket, stop_socket_path
from niuts_daemon.rt import in_thread

log = structlog.get_logger("control")


#: where the installed service's socket is (systemd's RuntimeDirectory=niuts)
INSTALLED_SOCKET = Path("/run/niuts/control.sock")


def default_socket_path() -> Path:
    """The socket when the config names none: the service's runtime directory, the installed
    service's socket (so that `niuts ctl` finds it without flags), else a per-user one."""
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0]) / "control.sock"
    if INSTALLED_SOCKET.is_socket():
        return INSTALLED_SOCKET
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "niuts" / "control.sock"
    return Path(f"/tmp/niuts-{os.getuid()}") / "control.sock"


def socket_path(cfg: ControlConfig) -> Path:
    """The control socket's path: ``control.socket`` when the config names one, else
    :func:`default_socket_path`."""
    return Path(cfg.socket) if cfg.socket else default_socket_path()


@dataclass(frozen=True)
class Peer:
    """A connected client's credentials (SO_PEERCRED, and its supplementary groups from /proc)."""

    pid: int
    uid: int
    gid: int
    groups: tuple[int, ...]

    @property
    def user(self) -> str:
        """The peer's user name (its uid as text when the user database has no name for it)."""
        try:
            return pwd.getpwuid(self.uid).pw_name
        except KeyError:
            return str(self.uid)

    def describe(self) -> dict:
        """The peer as log fields: pid, uid, gid, user name and groups."""
        return {"pid": self.pid, "uid": self.uid, "gid": self.gid, "user": self.user, "groups": list(self.groups)}


def peer_of(sock: socket.socket) -> Peer:
    """The credentials of the process at the other end of a connected Unix socket."""
    pid, uid, gid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    groups: tuple[int, ...] = ()
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Groups:"):
                groups = tuple(int(g) for g in line.split()[1:])
    except (OSError, ValueError):
        pass  # the peer is gone, or no /proc: its primary gid still counts
    return Peer(pid, uid, gid, groups)


def _ids(names: list[str], by_name) -> set[int]:
    out = set()
    for n in names:
        if str(n).isdigit():
            out.add(int(n))
        else:
            try:
                out.add(by_name(n))
            except KeyError:
                log.warning("control_unknown_name", name=n)
    return out


def is_operator(peer: Peer, cfg: ControlConfig, service_uid: int) -> tuple[bool, str]:
    """May this peer arm, fire and the rest of ``OPERATOR_ONLY``? (with the reason when not)"""
    if cfg.allow_service_user and peer.uid == service_uid:
        return True, "the service's own user"
    if peer.uid in _ids(cfg.operator_users, lambda n: pwd.getpwnam(n).pw_uid):
        return True, "operator user"
    gids = _ids(cfg.operator_groups, lambda n: grp.getgrnam(n).gr_gid)
    if peer.gid in gids or gids.intersection(peer.groups):
        return True, "operator group"
    return False, (
        f"user {peer.user} (uid {peer.uid}) is not an operator: control.operator_users / "
        f"control.operator_groups name who may"
    )


class Bucket:
    """A token bucket rate limit: ``rate`` requests per second on average, bursts of up to
    ``burst``."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst = rate, float(burst)
        self.tokens = float(burst)
        self.t = time.monotonic()

    def take(self) -> bool:
        """Take one token for a request: False (and nothing taken) when the bucket is empty."""
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class Client:
    """One connection's state: its writer, peer, whether it is an operator (and why not), its
    watch task."""

    def __init__(self, writer: asyncio.StreamWriter, peer: Peer, operator: tuple[bool, str]):
        self.writer = writer
        self.peer = peer
        self.operator = operator
        self.watch: asyncio.Task | None = None
        self.moving = 0  # robot motions this client waits on: it only reads meanwhile, like a watcher
        self.lock = asyncio.Lock()
        self.who = f"{peer.user} (pid {peer.pid})"  # looked up once: a user-database lookup may block

    async def send(self, data: bytes) -> None:
        """Write one or more reply lines; a client that does not read them within 2 s is
        disconnected (it never holds the daemon up)."""
        if self.writer.is_closing():
            return
        async with self.lock:
            self.writer.write(data)
            try:
                async with asyncio.timeout(2.0):  # a client that stops reading is not our problem
                    await self.writer.drain()
            except (TimeoutError, ConnectionError):
                self.writer.close()


class ControlServer:
    """The control socket's server: accepts connections, answers status/watch/STOP at once and
    runs the other commands one at a time from a queue (see the module docstring)."""

    def __init__(self, service, cfg: ControlConfig):
        self.svc = service
        self.ops = service.ops
        self.cfg = cfg
        self.path = socket_path(cfg)
        self.server: asyncio.base_events.Server | None = None
        self.clients: set[Client] = set()
        self.queue: asyncio.Queue = asyncio.Queue()
        self._worker: asyncio.Task | None = None
        self._handlers: set[asyncio.Task] = set()
        self._motions: set[asyncio.Task] = set()  # the robot motions' watchers (home, jog, ...)
        self.uid = os.getuid()
        self.stop_socket: StopSocket | None = None

    async def start(self) -> None:
        """Listen on the socket (refusing to replace a non-socket or a live daemon's socket), set
        its mode and group, and start the command queue; OSError when any of it fails."""
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o750)
        if self.path.exists() or self.path.is_symlink():
            if not self.path.is_socket():
                raise OSError(f"{self.path} exists and is not a socket: not replacing it")
            with contextlib.suppress(ConnectionRefusedError, FileNotFoundError):  # a live daemon answers
                r, w = await asyncio.open_unix_connection(str(self.path))
                w.close()
                raise OSError(f"{self.path}: another daemon is listening there")
            self.path.unlink()
        old = os.umask(0o177)  # never world-accessible, not even for a moment
        try:
            self.server = await asyncio.start_unix_server(
                self._connection, path=str(self.path), limit=self.cfg.max_request_bytes + 1
            )
        finally:
            os.umask(old)
        try:  # a socket the operators cannot reach (or anyone can) is no control socket: no READY
            os.chmod(self.path, self.cfg.mode)
            gid = None
            if self.cfg.group:
                try:
                    gid = grp.getgrnam(self.cfg.group).gr_gid
                except KeyError:
                    raise OSError(f"control.group {self.cfg.group!r}: no such group") from None
                os.chown(self.path, -1, gid)
        except OSError as exc:
            self.server.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            raise OSError(f"control socket {self.path}: cannot set its mode or group: {exc}") from None
        self._worker = asyncio.create_task(self._work(), name="control-queue")
        log.info("control_socket", path=str(self.path), mode=oct(self.cfg.mode), group=self.cfg.group)
        self.stop_socket = StopSocket(
            stop_socket_path(self.path),
            self.svc.off_first,
            self.stop_now,
            asyncio.get_running_loop(),
            max_request_bytes=self.cfg.max_request_bytes,
            idle_s=self.cfg.idle_timeout_s,
            peer_name=lambda s: peer_of(s).user,
        )
        try:
            self.stop_socket.listen(self.cfg.mode, gid)
        except OSError:
            await self.close()
            raise
        self.stop_socket.start()
        from niuts_daemon import rt

        rt.raise_threads(("stop-socket",))  # above the loop, as the watchdog: a STOP is never behind a stage
        log.info("stop_socket", path=str(self.stop_socket.path))

    async def close(self) -> None:
        """Stop listening, end any robot motion, close every connection, stop the queue and
        remove the socket file."""
        if self.server is not None:
            self.server.close()
        if self.stop_socket is not None:
            self.stop_socket.close()
        self.ops.moves.stop("daemon shutdown")
        if self._motions:
            await asyncio.wait(set(self._motions), timeout=2.0)
        for c in list(self.clients):
            if c.watch is not None:
                c.watch.cancel()
            c.writer.close()  # its handler sees the end of its stream and returns
        if self._worker is not None:
            self._worker.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._worker
        if self._handlers:
            await asyncio.wait(set(self._handlers), timeout=2.0)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    # -- connections ----------------------------------------------------------------------
    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is None:  # asyncio.start_server runs each connection's handler as a task
            raise RuntimeError("connection handler running outside a task")
        self._handlers.add(task)
        try:
            await self._serve(reader, writer)
        finally:
            self._handlers.discard(task)

    async def _serve(self, reader, writer) -> None:
        peer = peer_of(writer.get_extra_info("socket"))
        operator = is_operator(peer, self.cfg, self.uid)
        client = Client(writer, peer, operator)
        if len(self.clients) >= self.cfg.max_clients:
            await self._stop_only(reader, client)
            return
        self.clients.add(client)
        log.info("control_connect", operator=operator[0], **peer.describe())
        bucket = Bucket(self.cfg.rate_per_s, self.cfg.rate_burst)
        try:
            while True:
                try:
                    line = await self._read_line(reader, client)
                except TimeoutError:
                    log.warning("control_idle_closed", idle_s=self.cfg.idle_timeout_s, **peer.describe())
                    await client.send(
                        P.reply_error(None, "idle", f"nothing sent for {self.cfg.idle_timeout_s:g} s: closing")
                    )
                    return
                except asyncio.LimitOverrunError:
                    await client.send(
                        P.reply_error(
                            None, "too_large", f"request over the limit of {self.cfg.max_request_bytes} bytes: closing"
                        )
                    )
                    return
                except asyncio.IncompleteReadError as exc:
                    if exc.partial.strip():
                        await client.send(P.reply_error(None, "incomplete", "request not ended by a newline"))
                    return
                if not line.strip():
                    continue
                try:
                    req = P.parse_request(line.rstrip(b"\r\n"), self.cfg.max_request_bytes)
                except P.RequestError as exc:
                    log.warning("control_bad_request", code=exc.code, error=exc.message, uid=peer.uid)
                    await client.send(P.reply_error(exc.id, exc.code, exc.message))
                    continue
                if req.cmd == "stop":  # first, whatever else is queued
                    await self._stop(client, req)
                    continue
                if not bucket.take():
                    await client.send(
                        P.reply_error(req.id, "rate_limited", f"over {self.cfg.rate_per_s:g} requests/s: slow down")
                    )
                    continue
                if req.cmd in P.OPERATOR_ONLY and not operator[0]:
                    log.warning("control_refused", cmd=req.cmd, reason=operator[1], **peer.describe())
                    await client.send(P.reply_error(req.id, "not_authorized", f"{req.cmd}: {operator[1]}"))
                    continue
                if req.cmd == "status":
                    await client.send(P.reply_ok(req.id, P.clean(self.ops.status())))
                elif req.cmd == "watch":
                    if client.watch is not None:
                        client.watch.cancel()
                    client.watch = asyncio.create_task(self._watch(client, req), name="control-watch")
                elif req.cmd == "unwatch":
                    if client.watch is not None:
                        client.watch.cancel()
                        client.watch = None
                    await client.send(P.reply_ok(req.id))
                else:
                    await self.queue.put((client, req))
        except (ConnectionError, OSError):
            pass
        finally:
            if client.watch is not None:
                client.watch.cancel()
            self.clients.discard(client)
            writer.close()
            log.info("control_disconnect", pid=peer.pid, uid=peer.uid)

    async def _read_line(self, reader: asyncio.StreamReader, client: Client) -> bytes:
        """The next request line; TimeoutError after ``idle_timeout_s`` of silence, unless the
        client watches or waits on a robot motion (it only reads then)."""
        while True:
            try:
                async with asyncio.timeout(self.cfg.idle_timeout_s):
                    return await reader.readuntil(b"\n")
            except TimeoutError:
                if (client.watch is None or client.watch.done()) and not client.moving:
                    raise

    async def _stop_only(self, reader: asyncio.StreamReader, client: Client) -> None:
        """A connection beyond ``max_clients``: one line, within ``stop_only_timeout_s``; a STOP
        is carried out, anything else is answered busy. Never counted among the clients."""
        peer = client.peer
        log.warning("control_stop_only", reason="too many clients", **peer.describe())
        busy = f"{self.cfg.max_clients} clients connected already: only STOP is taken on this connection"
        try:
            async with asyncio.timeout(self.cfg.stop_only_timeout_s):
                line = await reader.readuntil(b"\n")
            try:
                req = P.parse_request(line.rstrip(b"\r\n"), self.cfg.max_request_bytes)
            except P.RequestError as exc:
                await client.send(P.reply_error(exc.id, "busy", busy))
                return
            if req.cmd == "stop":
                await self._stop(client, req)
            else:
                await client.send(P.reply_error(req.id, "busy", busy))
        except (TimeoutError, asyncio.LimitOverrunError, asyncio.IncompleteReadError, ConnectionError, OSError):
            await client.send(P.reply_error(None, "busy", busy))
        finally:
            client.writer.close()

    async def _stop(self, client: Client, req) -> None:
        """Power off and disarm now, answer the STOP, then tell the requesters of every
        dropped queued command. Nothing in it raises past the power off."""
        result, dropped = self._stop_and_drop(client.who)
        await client.send(P.reply_ok(req.id, result))
        await self._tell_cancelled(dropped, client.who)

    async def stop_now(self, who: str) -> dict:
        """The STOP socket's STOP in the loop, after its thread sent the enable off: as the
        control socket's (:meth:`_stop`); the result its thread answers with. Never raises."""
        result, dropped = self._stop_and_drop(who)
        await self._tell_cancelled(dropped, who)
        return result

    def _stop_and_drop(self, who: str) -> tuple[dict, list]:
        """The trip line, disarm, the verified write; every queued command dropped. Never raises."""
        try:
            result = self.ops.stop(who)
        except Exception as exc:  # the trip line went first; say so, and keep the socket serving
            log.error("control_stop_failed", error=repr(exc))
            self.svc.supervisor.stop(who=who, reason="operator stop")
            result = {"mode": self.svc.supervisor.mode.value, "error": repr(exc)}
        dropped = []
        while not self.queue.empty():
            dropped.append(self.queue.get_nowait())
        log.warning("control_stop", by=who, dropped=len(dropped))
        return {**result, "dropped": len(dropped)}, dropped

    async def _tell_cancelled(self, dropped: list, who: str) -> None:
        for c, r in dropped:
            await c.send(P.reply_error(r.id, "cancelled", f"{r.cmd}: cancelled by STOP from {who}"))

    async def _watch(self, client: Client, req) -> None:
        try:
            while not client.writer.is_closing():
                await client.send(P.event(req.id, "event", P.clean(self.ops.status())))
                await asyncio.sleep(1.0 / req.hz)
        except asyncio.CancelledError:
            pass

    # -- the queue of state-changing commands ----------------------------------------------
    async def _work(self) -> None:
        while True:
            client, req = await self.queue.get()
            try:
                result = await self._run(client, req)
            except Refused as exc:
                await client.send(P.reply_error(req.id, "refused", f"{req.cmd}: {exc}"))
            except (
                Exception
            ) as exc:  # a command's own failure (a device error): told, logged, power stays as the interlocks say
                log.error("control_command_failed", cmd=req.cmd, error=repr(exc))
                await client.send(P.reply_error(req.id, "failed", f"{req.cmd}: {exc}"))
            else:
                await client.send(P.reply_ok(req.id, P.clean(result)))

    async def _run(self, client: Client, req) -> dict:
        who = client.who
        log.warning("control_command", cmd=req.cmd, by=who)
        o = self.ops
        if req.cmd == "arm":
            return await o.arm(who, operator=client.peer.user)
        if req.cmd == "fire":
            return await o.fire(who, operator=client.peer.user)
        if req.cmd == "acknowledge":
            return await o.acknowledge(who)
        if req.cmd == "track":
            return o.track(req.on)
        if req.cmd == "follow":
            return await o.follow(req.on)
        if req.cmd == "plan":
            if isinstance(req, P.AbsolutePlan):
                # the planning scan is read off the event loop: the cycles run on meanwhile
                scan = None
                if req.volume:
                    scan = await asyncio.wrap_future(in_thread("planning-scan-read", read_planning_scan, req.volume))
                return o.load_absolute_plan(req.name, [s.model_dump() for s in req.spots], req.volume, scan)
            return o.load_plan(req.name, [s.model_dump() for s in req.spots])
        if req.cmd == "plan_record":
            return o.plan_record()
        if req.cmd == "record":
            return await self.svc.set_recording(req.on)
        if req.cmd == "template":

            async def progress(st: dict) -> None:
                await client.send(P.event(req.id, "progress", st))

            # the clip takes its time: run it beside the queue, so STOP and the rest are not held up
            asyncio.create_task(self._long(client, req, o.template(req.seconds, req.rois, progress)), name="template")
            return {"started": True, "seconds": req.seconds}
        if req.cmd in P.MOTIONS:
            return await self._motion(client, req)
        if req.cmd == "shutdown":
            self.svc.stop_reason = f"shutdown by {who}"
            self.svc.stop_event.set()
            return {"stopping": True}
        raise Refused(f"unknown command {req.cmd!r}")

    async def _motion(self, client: Client, req) -> dict:
        """Start a robot motion (refused at once, nothing moved, when it may not), answer
        ``started``, and stream its progress and its end beside the queue, as ``template`` does:
        STOP and the rest are not held up while the robot moves. A scan records a session
        around its motion."""
        moves = self.ops.moves
        args = {k: v for k, v in req.model_dump().items() if k not in ("id", "cmd", "speed")}
        recording = None
        if req.cmd == "scan":
            args = {"axis": req.axis, "distance": req.length_mm}
            if self.svc.session_recorder is not None:
                raise Refused("a session recording is running: record off first (a scan records its own)")

            async def record() -> None:  # after every check, before the first setpoint: the whole scan recorded
                nonlocal recording
                recording = (await self.svc.set_recording(True))["recording"]

            try:
                m = await moves.start("scan", speed=req.speed_mm_s, prepare=record, **args)
            except Exception:
                if recording is not None:
                    await self.svc.set_recording(False)
                raise
        else:
            m = await moves.start(req.cmd, speed=req.speed, **args)

        async def progress(st: dict) -> None:
            await client.send(P.event(req.id, "progress", P.clean(st)))

        async def run() -> dict:
            try:
                st = await moves.wait(m, progress)
                if recording is not None:  # the frames captured at the goal are still on their way in
                    await asyncio.sleep(3 * self.svc.cfg.service.frame_period_s + 0.1)
            finally:
                if recording is not None:
                    closed = (await self.svc.set_recording(False))["recording"]
            if recording is not None:
                st = {**st, "recording": closed}
            return st

        task = asyncio.create_task(self._long(client, req, run()), name=f"motion {req.cmd}")
        self._motions.add(task)
        client.moving += 1

        def ended(t: asyncio.Task) -> None:
            self._motions.discard(t)
            client.moving -= 1

        task.add_done_callback(ended)
        return {"started": True, **P.clean(m.status()), **({"recording": recording} if recording else {})}

    async def _long(self, client: Client, req, coro) -> None:
        try:
            result = await coro
        except Refused as exc:
            await client.send(P.reply_error(req.id, "refused", f"{req.cmd}: {exc}"))
        except Exception as exc:
            log.error("control_command_failed", cmd=req.cmd, error=repr(exc))
            await client.send(P.reply_error(req.id, "failed", f"{req.cmd}: {exc}"))
        else:
            await client.send(P.event(req.id, "done", P.clean(result)))
