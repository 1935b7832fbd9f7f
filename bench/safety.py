#!/usr/bin/env python3
"""Fault-to-power-off time for every fault kind, measured at the simulated HIFU output module.

The daemon (``Service``) runs in this process on the simulated room, with its HIFU output on a
simulated Modbus TCP module in another process (``simroom.devices.modbus_module``, which logs every
change of its outputs with its CLOCK_MONOTONIC time), axis X on a simulated CiA 402 drive
(virtual CAN bus), axis Y on a simulated SCL drive (pty), axis Z in the room. The target is
still (no breathing), so power is on whenever the operator has armed and fired. Each
injection: power on, inject one fault, wait for the module's log to show power off (level 0
or enable off), restore, acknowledge. The time is from the moment the faulty input reaches the
daemon to the module's logged power-off:

* correlation_drop: the first frame whose texture is gone (contact loss) is handed to the daemon
* servo_error: the first frame with the target shifted by 3 mm is handed to the daemon
* frozen_stream: the first repeated (identical) frame is handed to the daemon
* stale_frames: the stream stops (no frame is handed to the daemon from then on; the moment
  falls anywhere between two frames, as a pulled imaging cable's does). Power goes off at
  ``service.stale_off_periods`` (1.4 periods, 46.7 ms at 30 fps) from the last frames' arrival,
  so the time from the fault is at most 1.4 periods plus the write (the fault latches at
  ``stale_frame_periods``, 2). A pulled imaging cable is this kind: the
  OpenIGTLink source reconnects in the background and hands the cycle no frame, the same path
* deadline_miss: the end of the stage that overran the cycle budget
* drive_fault: the simulated CiA 402 drive faults (its EMCY goes on the bus)
* heartbeat_lost: the drive stops sending its heartbeat (so this includes the age limit,
  ``max_heartbeat_age_ms``, 25 ms, less the time since the last heartbeat, 0-10 ms: timed from
  the fault itself, not from when the daemon could know)
* serial_silent: the SCL drive goes silent (so this includes the poll gap, 5 ms, and the reply
  timeout, 21.8 ms for IE at 9600 baud, less what of it had passed)
* modbus_failure: the module starts refusing writes, timed from the module's own time of it
  (the daemon then goes silent and the module's own host watchdog, 100 ms, turns it off)
* modbus_silent: the module answers nothing and hears nothing (its cable pulled), timed from the
  module's own time of it: only its host watchdog (100 ms) can turn it off, within 100 ms of the
  daemon's last request before the fault, so at most the watchdog and one tick (2 ms) after it
* readback_mismatch: the module's level stops following its register
* cycle_hung: the event loop blocks (the watchdog thread, own connection, turns it off)
* process_killed: SIGKILL of a whole daemon process (its guard process sees the end of its pipe)
* process_frozen: SIGSTOP of a whole daemon process for 1 s (its guard sees it stopped)
* gil_held: a C call holding the interpreter lock for 500 ms in the daemon's event loop (the
  guard sees the heartbeat stop, ``guard.guard_ms``)
* sigterm: SIGTERM of a whole daemon process (its orderly stop writes the safe state first)
* disk_full: STOP through the STOP socket (where ``niuts ctl stop`` sends it) just after the
  treatment record's filesystem filled up (timed from the STOP line's send)
* socket_flood: STOP through the STOP socket on a new connection while every control slot
  (``max_clients``) and every STOP-socket slot is held by an idle connection (timed from the
  STOP line's send)

The simulated module runs at SCHED_FIFO 60 where the machine allows it (``--module-fifo``):
it stands for dedicated hardware, which answers within a fraction of a millisecond. At normal
scheduling it is a Python process that waits for a CPU behind the room's renderer on a 2-core
machine, and that wait (up to 4 ms, measured) would be counted as the daemon's. The simulated
drives' threads (the CiA 402 drive's loop and heartbeat sender, the SCL drive's server) and the
python-can listeners run at SCHED_FIFO 60 likewise (``--devices-fifo``): they stand for
firmware, and as Python threads at normal scheduling on a loaded 2-core machine a 10 ms
heartbeat showed gaps of 30-60 ms, which the 25 ms limit would rightly call lost (the daemon's
own CAN listener is among them: the threads are told apart by name only). The daemon's loop
runs at normal scheduling here, without the real-time slot its systemd unit gives it, unless
``--daemon-fifo PRIO`` gives it one (SCHED_FIFO with reset-on-fork, as the unit's
``CPUSchedulingResetOnFork=yes`` does: its spawned workers and threads start at normal scheduling,
and the service raises its watchdog above the loop). On a loaded machine a loop at normal
scheduling stalls past the drives' 30 ms consumer time of the master's heartbeat, and "power not
on" failures follow; the figures of the kinds that are measured are not affected by the choice
beyond that.

    python bench/safety.py --json bench/results/safety.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder, so the installed project is what runs
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import canopen  # noqa: E402

from drivers.imaging.fault_injection import Injector  # noqa: E402
from niuts_daemon import logs  # noqa: E402
from niuts_daemon.config import parse_config  # noqa: E402
from niuts_daemon.service import Service  # noqa: E402
from niuts_daemon.stats import summarize, write_json  # noqa: E402
from simroom.devices.cia402_drive import SimCia402Drive  # noqa: E402
from simroom.devices.realtime import raise_threads  # noqa: E402
from simroom.devices.scl_drive import SimSclDrive  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KINDS = (
    "correlation_drop",
    "servo_error",
    "frozen_stream",
    "stale_frames",
    "deadline_miss",
    "drive_fault",
    "heartbeat_lost",
    "serial_silent",
    "modbus_failure",
    "modbus_silent",
    "readback_mismatch",
    "cycle_hung",
)
#: faults of the whole daemon process, each against a daemon in a process of its own
PROCESS_KINDS = ("process_killed", "process_frozen", "gil_held", "sigterm")
#: STOP through the control socket while something else is wrong
STOP_KINDS = ("disk_full", "socket_flood")


class ModuleLog:
    """Tails the output module's JSON-lines log."""

    def __init__(self, path: Path):
        self.f = open(path)
        self.entries: list[dict] = []
        self._partial = ""

    def poll(self) -> None:
        """New whole lines only: the module may be in the middle of writing the last one."""
        text = self._partial + self.f.read()
        lines = text.split("\n")
        self._partial = lines.pop()
        for line in lines:
            if line.strip():
                self.entries.append(json.loads(line))

    def powered_at(self, t: float) -> bool:
        self.poll()
        before = [e for e in self.entries if e["t"] < t]
        return bool(before) and before[-1]["enable"] and before[-1]["level"] > 0

    async def off_after(self, t: float, timeout: float = 3.0) -> float | None:
        if t is None:
            return None
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            self.poll()
            for e in self.entries:
                if e["t"] >= t and not (e["enable"] and e["level"] > 0) and not e["why"].startswith("knob"):
                    return e["t"]
            await asyncio.sleep(0.001)
        return None


def config(module_port: int, can_channel: str, scl_port: str):
    d = tomllib.loads((REPO / "config.toml").read_text())
    d["sim"]["breathing_pp_mm"] = [0.0, 0.0, 0.0]
    d["sim"]["drift_mm"] = (
        0.0  # still: the robot does not follow here, and a 1 mm drift takes the error past the power law's zero
    )
    d["service"]["auto_follow"] = False
    d["service"]["startup_timeout_s"] = 120.0  # a loaded shared machine: start-up is not what is measured
    d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": module_port}
    bus = {"interface": "virtual", "channel": can_channel}
    d["motion"]["axes"] = [
        {"joint": "X", "drive": {"backend": "cia402", "bus": bus, "node_id": 2, "counts_per_unit": 1500.83}},
        {
            "joint": "Y",
            "max_status_age_ms": 150.0,
            "drive": {"backend": "scl", "port": scl_port, "steps_per_unit": 100.0},
        },
        {"joint": "Z", "drive": {"backend": "sim"}},
    ]
    return parse_config(d)


class Bench:
    def __init__(self, n: int, module_fifo: int = 60, devices_fifo: int = 60):
        self.n = n
        self.module_fifo = module_fifo
        self.devices_fifo = devices_fifo
        self.devices_sched: set[str] = set()
        self.module_sched: set[str] = set()
        self.tmp = Path(tempfile.mkdtemp(prefix="niuts-safety-"))
        self.results: dict[str, list[float]] = {}
        self.failures: dict[str, int] = {}
        self.why: dict[str, list[str]] = {}
        self.skipped: dict[str, int] = {}
        self.kind_limit_s = 180.0
        self.notes: dict[str, str] = {}

    async def start_module(self) -> tuple[subprocess.Popen, int, ModuleLog]:
        log = self.tmp / f"module-{time.monotonic_ns()}.jsonl"
        proc = subprocess.Popen(
            [sys.executable, "-m", "simroom.devices.modbus_module", "--log", str(log), "--fifo", str(self.module_fifo)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        ready = json.loads(proc.stdout.readline())
        self.module_sched.add(ready["sched"])
        return proc, ready["port"], ModuleLog(log)

    def raise_devices(self) -> None:
        """The simulated drives' threads and the CAN listeners at ``devices_fifo`` (once the
        daemon's bus is open: its listener is a thread of the same name)."""
        got = raise_threads(self.devices_fifo, ("sim-cia402", "sim-scl", "Cyclic send task", "Notifier for bus"))
        self.devices_sched.update(got.values() or ["other"])

    async def knob(self, proc, cmd: str) -> float:
        """A knob of the module (its reply is read in a thread: the daemon's loop runs on)."""

        def ask() -> float:
            proc.stdin.write(cmd + "\n")
            proc.stdin.flush()
            return json.loads(proc.stdout.readline())["t"]

        return await asyncio.to_thread(ask)

    async def power_on(self, svc: Service, mlog=None, timeout: float = 5.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for a in svc.axes:
                try:
                    if a.state.value == "fault" and hasattr(a, "reset_fault"):
                        await a.reset_fault()
                    if a.state.value == "inactive":
                        await a.activate()
                except Exception:
                    pass
            try:
                if svc.power.state.value == "fault":
                    await svc.power.connect()
                if svc.power.state.value == "inactive":
                    await svc.power.activate()
            except Exception:
                pass
            if not svc.power.output[1]:
                if svc.supervisor.faults:  # acknowledging disarms: only when something is latched
                    svc.supervisor.acknowledge()
                if svc.supervisor.mode.value == "DISARMED":
                    svc.supervisor.arm(time.monotonic())
                if svc.supervisor.mode.value == "ARMED":
                    svc.supervisor.fire(time.monotonic())
            elif svc.supervisor.mode.value == "IRRADIATING" and (mlog is None or mlog.powered_at(time.monotonic())):
                return True  # on, as the module itself says
            await asyncio.sleep(0.01)
        return False

    def record(self, kind: str, t_inj: float | None, t_off: float | None) -> None:
        if t_inj is None or t_off is None:
            self.failures[kind] = self.failures.get(kind, 0) + 1
            why = "no injection" if t_inj is None else "power did not go off"
            self.why.setdefault(kind, []).append(why)
            return
        self.results.setdefault(kind, []).append((t_off - t_inj) * 1e3)

    async def run_kinds(self, kinds) -> None:
        """Each kind in a fresh session (module, drives, daemon), so that no kind's aftermath
        weighs on the next one's figures."""
        for kind in kinds:
            await self._session([kind])

    async def _session(self, kinds) -> None:
        proc, port, mlog = await self.start_module()
        chan = f"bench-safety-{os.getpid()}"
        net = canopen.Network()
        net.connect(interface="virtual", channel=chan)
        drive = SimCia402Drive(net, 2, fifo=self.devices_fifo).start()
        scl = SimSclDrive().start()
        cfg = config(port, chan, scl.path)
        svc = Service(cfg)
        task = asyncio.create_task(svc.run())
        while svc.cycle.latest is None:
            if task.done():
                raise SystemExit(f"service did not start: {task.result()}")
            await asyncio.sleep(0.05)
        self.raise_devices()
        injectors = []
        for s in svc.sources:
            s.inner = Injector(s.inner)
            injectors.append(s.inner)
        t0 = time.monotonic()  # the cycle's frames in flight when they were put in came past them: wait for theirs
        while any(j.t_last_ok is None for j in injectors) and time.monotonic() - t0 < 5:
            await asyncio.sleep(0.01)
        fwd = svc.cycle.kin.forward
        slow = {"on": False, "t": None}

        def forward(q):
            if slow["on"]:
                slow["on"] = False
                time.sleep(cfg.service.cycle_budget_ms / 1000.0 + 0.002)
                slow["t"] = time.monotonic()
            return fwd(q)

        svc.cycle.kin.forward = forward
        try:
            for kind in kinds:
                attempts = 0
                t_kind = time.monotonic()
                while len(self.results.get(kind, [])) < self.n and attempts < 2 * self.n:
                    attempts += 1
                    if time.monotonic() - t_kind > self.kind_limit_s:
                        self.why.setdefault(kind, []).append(f"stopped after {self.kind_limit_s:.0f} s")
                        break
                    if not await self.power_on(svc, mlog):
                        self.failures[kind] = self.failures.get(kind, 0) + 1
                        last = svc.cycle.latest
                        self.why.setdefault(kind, []).append(
                            f"power not on: {sorted(svc.supervisor.faults)} {last.verdict.reasons if last else ''} "
                            f"{[(a.name, a.state.value, a.fault_reason) for a in svc.axes if a.state.value != 'active']} "
                            f"power {svc.power.state.value}"
                        )
                        continue
                    await asyncio.sleep(0.02)
                    t_inj, t_off = None, None
                    if kind in ("correlation_drop", "servo_error", "frozen_stream"):
                        mode = {"correlation_drop": "noise", "servo_error": "shift", "frozen_stream": "freeze"}[kind]
                        for j in injectors:
                            j.set(mode)
                        t0 = time.monotonic()
                        while any(j.t_first is None for j in injectors) and time.monotonic() - t0 < 1:
                            await asyncio.sleep(0.001)
                        t_inj = min(j.t_first for j in injectors if j.t_first is not None)
                        t_off = await mlog.off_after(t_inj)
                        for j in injectors:
                            j.set(None)
                        await asyncio.sleep(0.2)  # re-acquisition
                    elif kind == "stale_frames":
                        t_inj = time.monotonic()  # from the fault itself: no frame is handed over from now on
                        for j in injectors:
                            j.set("withhold")
                        t_off = await mlog.off_after(t_inj)
                        for j in injectors:
                            j.set(None)
                        await asyncio.sleep(0.2)
                    elif kind == "deadline_miss":
                        slow["on"], slow["t"] = True, None
                        t0 = time.monotonic()
                        while slow["t"] is None and time.monotonic() - t0 < 1:
                            await asyncio.sleep(0.001)
                        t_inj = slow["t"]
                        t_off = await mlog.off_after(t_inj)
                    elif kind == "drive_fault":
                        t_inj = time.monotonic()
                        drive.inject_fault()
                        t_off = await mlog.off_after(t_inj)
                    elif kind == "heartbeat_lost":
                        t_inj = time.monotonic()  # from the fault itself: the drive stops sending
                        drive.mute_heartbeat()
                        t_off = await mlog.off_after(t_inj)
                        drive.mute_heartbeat(False)
                        await asyncio.sleep(0.05)
                    elif kind == "serial_silent":
                        t_inj = time.monotonic()
                        scl.mode = "silent"
                        t_off = await mlog.off_after(t_inj)
                        await asyncio.sleep(0.15)
                        scl.mode = "ok"
                    elif kind == "modbus_failure":
                        t_inj = await self.knob(proc, "fail on")
                        t_off = await mlog.off_after(t_inj)
                        await self.knob(proc, "fail off")
                    elif kind == "modbus_silent":
                        t_inj = await self.knob(proc, "silent on")
                        t_off = await mlog.off_after(t_inj)
                        await self.knob(proc, "silent off")
                    elif kind == "readback_mismatch":
                        t_inj = await self.knob(proc, "stuck on")
                        t_off = await mlog.off_after(t_inj)
                        await self.knob(proc, "stuck off")
                    elif kind == "cycle_hung":
                        t_inj = time.monotonic()
                        time.sleep(0.15)  # the event loop is blocked
                        t_off = await mlog.off_after(t_inj)
                    if t_inj is not None and not mlog.powered_at(t_inj):
                        self.skipped[kind] = (
                            self.skipped.get(kind, 0) + 1
                        )  # already off (another fault): not a measurement
                        if os.environ.get("NIUTS_BENCH_DEBUG"):
                            print(
                                "skip",
                                kind,
                                round(t_inj, 4),
                                [(round(e["t"], 4), e["level"], e["enable"], e["why"]) for e in mlog.entries[-4:]],
                                dict(svc.supervisor.faults),
                                flush=True,
                            )
                        continue
                    self.record(kind, t_inj, t_off)
                print(
                    f"  {kind}: {len(self.results.get(kind, []))} measured, {self.failures.get(kind, 0)} failed, "
                    f"{self.skipped.get(kind, 0)} skipped (power already off)"
                    + (f" ({self.why[kind][-1]})" if kind in self.why else ""),
                    flush=True,
                )
        finally:
            svc.stop_event.set()
            await task
            drive.stop()
            net.disconnect()
            scl.close()
            proc.stdin.close()
            proc.wait(timeout=10)

    async def run_stop_kinds(self, n: int, kind: str) -> None:
        """STOP through the real control socket while something else is wrong, timed from the
        STOP line's send to the module's power off:

        * disk_full: the treatment records' filesystem (a 4 MiB tmpfs, or /dev/full under the
          record where mounting is not allowed) is filled just before the STOP;
        * socket_flood: every one of ``max_clients`` slots is held by an idle connection, and
          the STOP comes on one more."""
        proc, port, mlog = await self.start_module()
        chan = f"bench-safety-{os.getpid()}"
        net = canopen.Network()
        net.connect(interface="virtual", channel=chan)
        drive = SimCia402Drive(net, 2, fifo=self.devices_fifo).start()
        scl = SimSclDrive().start()
        records = self.tmp / f"records-{kind}"
        records.mkdir()
        mounted = kind == "disk_full" and _mount_tmpfs(records)
        d = config(port, chan, scl.path).model_dump()
        d["service"]["treatment_records"] = str(records)
        d["control"]["socket"] = str(self.tmp / f"{kind}.sock")
        cfg = parse_config(d)
        svc = Service(cfg, control=True)
        task = asyncio.create_task(svc.run())
        while svc.cycle.latest is None or svc.control is None:
            if task.done():
                raise SystemExit(f"service did not start: {task.result()}")
            await asyncio.sleep(0.05)
        self.raise_devices()
        self.notes[kind] = "tmpfs filled" if mounted else ("/dev/full under the record" if kind == "disk_full" else "")
        sock = cfg.control.socket
        try:
            attempts = 0
            while len(self.results.get(kind, [])) < n and attempts < 2 * n:
                attempts += 1
                svc.controls.planned_level = cfg.hifu.planned_level  # a STOP sets it to 0; fire (here) does not
                stop_sock = str(svc.control.stop_socket.path)  # where `niuts ctl stop` sends it
                idle, undo = [], None
                if kind == "socket_flood":  # every control slot, and every STOP-socket slot, held idle
                    # (made before power is on: the bench's own connects run on the daemon's loop here)
                    for _ in range(cfg.control.max_clients - len(svc.control.clients)):
                        idle.append(await asyncio.open_unix_connection(sock))
                    for _ in range(svc.control.stop_socket.max_conns):
                        idle.append(await asyncio.open_unix_connection(stop_sock))
                    await asyncio.sleep(0.3)
                if not await self.power_on(svc, mlog):
                    for _, iw in idle:
                        iw.close()
                    self.failures[kind] = self.failures.get(kind, 0) + 1
                    self.why.setdefault(kind, []).append(f"power not on: {dict(svc.supervisor.faults)}")
                    continue
                await asyncio.sleep(0.02)
                if kind == "disk_full":
                    undo = _fill(records, svc.treatment_record, mounted)
                r, w = await asyncio.open_unix_connection(stop_sock)
                t_inj = time.monotonic()
                if not mlog.powered_at(t_inj):
                    self.skipped[kind] = self.skipped.get(kind, 0) + 1
                    t_inj = None
                else:
                    w.write(b'{"id": 1, "cmd": "stop"}\n')
                    await w.drain()
                t_off = await mlog.off_after(t_inj)
                reply = await asyncio.wait_for(r.readline(), 5) if t_inj is not None else b""
                if t_inj is not None and b'"ok": true' not in reply:
                    self.why.setdefault(kind, []).append(f"STOP answered {reply[:200]!r}")
                    t_off = None
                w.close()
                for _, iw in idle:
                    iw.close()
                if undo is not None:
                    undo()
                if t_inj is not None:
                    self.record(kind, t_inj, t_off)
                await asyncio.sleep(0.1)
        finally:
            svc.stop_event.set()
            await task
            drive.stop()
            net.disconnect()
            scl.close()
            proc.stdin.close()
            proc.wait(timeout=10)
            if mounted:
                subprocess.run(["umount", str(records)], check=False)
        print(
            f"  {kind}: {len(self.results.get(kind, []))} measured, {self.failures.get(kind, 0)} failed, "
            f"{self.skipped.get(kind, 0)} skipped (power already off)",
            flush=True,
        )

    async def _daemon(self, cfg_path: Path):
        """A whole daemon process (``tests.helpers.armed_daemon``), on: the process, or None."""
        child = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "tests.helpers.armed_daemon",
            str(cfg_path),
            cwd=REPO,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
        )
        return child

    async def _ask(self, child, cmd: str, want: str, timeout: float = 30.0) -> str | None:
        """A command to the armed daemon, and its answer (the line starting with ``want``)."""
        child.stdin.write(cmd.encode() + b"\n")
        await child.stdin.drain()
        try:
            async with asyncio.timeout(timeout):
                while True:
                    line = (await child.stdout.readline()).decode()
                    if not line:
                        return None
                    if line.startswith(want):
                        return line.strip()
        except TimeoutError:
            return None

    async def run_process(self, n: int, kind: str) -> None:
        """Faults of the whole daemon process, timed at the module from the fault itself:

        * process_killed (SIGKILL) and sigterm (its orderly stop): a fresh daemon each time;
        * process_frozen (SIGSTOP for 1 s, then SIGCONT) and gil_held (a C call holding the
          interpreter lock in the event loop for 500 ms): up to 5 injections per daemon, re-armed
          in between.

        With a Modbus TCP output the daemon spawns the guard process, which is what turns
        power off for killed, frozen and GIL held; the module's host watchdog is the layer
        below."""
        proc, port, mlog = await self.start_module()
        d = tomllib.loads((REPO / "config.toml").read_text())
        d["sim"]["breathing_pp_mm"] = [0.0, 0.0, 0.0]
        d["sim"]["drift_mm"] = 0.0
        d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": port}
        d["service"]["startup_timeout_s"] = 120.0
        cfg_path = self.tmp / "kill.json"
        cfg_path.write_text(parse_config(d).model_dump_json())
        per_daemon = 1 if kind in ("process_killed", "sigterm") else 5
        attempts = 0
        try:
            while len(self.results.get(kind, [])) < n and attempts < 2 * n:
                child = await self._daemon(cfg_path)
                try:
                    try:
                        line = await asyncio.wait_for(child.stdout.readline(), 60)
                    except TimeoutError:
                        line = b"(no power within 60 s)"
                    if line.strip() != b"on":
                        attempts += 1
                        self.failures[kind] = self.failures.get(kind, 0) + 1
                        self.why.setdefault(kind, []).append(
                            f"the daemon did not come on: {line.strip().decode(errors='replace')}"
                        )
                        continue
                    for k in range(per_daemon):
                        if len(self.results.get(kind, [])) >= n:
                            break
                        attempts += 1
                        if k and await self._ask(child, "arm", "on") is None:
                            self.why.setdefault(kind, []).append("not on again after re-arming")
                            break
                        await asyncio.sleep(0.2)
                        t0 = time.monotonic()
                        if not mlog.powered_at(t0):  # another fault (a late frame) turned it off meanwhile
                            self.skipped[kind] = self.skipped.get(kind, 0) + 1
                            if per_daemon == 1 or await self._ask(child, "arm", "on") is None:
                                break
                            continue
                        if kind == "gil_held":
                            got = await self._ask(child, "gil", "gil")
                            t_inj = float(got.split()[1]) if got else None
                            t_off = await mlog.off_after(t_inj)
                            await asyncio.sleep(0.6)
                        elif kind == "process_frozen":
                            t_inj = time.monotonic()
                            child.send_signal(signal.SIGSTOP)
                            t_off = await mlog.off_after(t_inj, timeout=1.0)
                            await asyncio.sleep(max(0.0, t_inj + 1.0 - time.monotonic()))
                            child.send_signal(signal.SIGCONT)
                            await asyncio.sleep(0.3)
                        else:
                            t_inj = time.monotonic()
                            child.send_signal(signal.SIGKILL if kind == "process_killed" else signal.SIGTERM)
                            t_off = await mlog.off_after(t_inj)
                        if t_inj is not None and not mlog.powered_at(t_inj):
                            self.skipped[kind] = self.skipped.get(kind, 0) + 1
                            continue
                        self.record(kind, t_inj, t_off)
                    if child.returncode is None:
                        child.send_signal(signal.SIGTERM)
                    await asyncio.wait_for(child.wait(), 30)
                finally:
                    if child.returncode is None:
                        child.kill()
                        await child.wait()
                # the killed daemon's simulated room goes when its socket closes
                await asyncio.sleep(0.5)
        finally:
            proc.stdin.close()
            proc.wait(timeout=10)
        print(
            f"  {kind}: {len(self.results.get(kind, []))} measured, {self.failures.get(kind, 0)} failed, "
            f"{self.skipped.get(kind, 0)} skipped (power already off)",
            flush=True,
        )


def _mount_tmpfs(path: Path) -> bool:
    """A 4 MiB tmpfs at ``path`` (root only); False where mounting is not allowed."""
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def _fill(records: Path, record, mounted: bool):
    """Fill the record's filesystem; returns what undoes it."""
    if mounted:
        filler = records / "filler"
        try:
            with open(filler, "wb") as f:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
        except OSError:
            pass  # full
        return lambda: filler.unlink(missing_ok=True)
    saved = os.dup(record._fd)
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, record._fd)
    os.close(full)

    def undo() -> None:
        os.dup2(saved, record._fd)
        os.close(saved)

    return undo


def _sched_name() -> str:
    pol = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    name = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}.get(pol, str(pol))
    return name if name == "other" else f"{name} {os.sched_getparam(0).sched_priority}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200, help="injections per fault kind")
    ap.add_argument("--kills", type=int, default=20, help="injections per kind of whole-process fault")
    ap.add_argument("--kinds", default=",".join(KINDS + STOP_KINDS + PROCESS_KINDS), help="comma-separated subset")
    ap.add_argument(
        "--module-fifo",
        type=int,
        default=60,
        metavar="PRIO",
        help="SCHED_FIFO priority of the simulated output module, which stands for dedicated "
        "hardware (0: normal scheduling, a Python process waiting for a CPU)",
    )
    ap.add_argument(
        "--devices-fifo",
        type=int,
        default=60,
        metavar="PRIO",
        help="SCHED_FIFO priority of the simulated drives' threads and the CAN listeners, which stand for "
        "firmware (0: normal scheduling)",
    )
    ap.add_argument(
        "--daemon-fifo",
        type=int,
        default=0,
        metavar="PRIO",
        help="SCHED_FIFO priority (with reset-on-fork) of the in-process daemon's loop, as its systemd unit gives "
        "it (0: normal scheduling)",
    )
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    logs.configure("json", "error")
    if args.daemon_fifo:
        try:
            flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
            os.sched_setscheduler(0, flags, os.sched_param(args.daemon_fifo))
        except OSError as exc:
            print(f"--daemon-fifo {args.daemon_fifo} refused ({exc}): the daemon runs at normal scheduling", flush=True)
    b = Bench(args.n, args.module_fifo, args.devices_fifo)
    t0 = time.monotonic()
    kinds = [k for k in args.kinds.split(",") if k]
    asyncio.run(b.run_kinds([k for k in kinds if k in KINDS]))
    for kind in STOP_KINDS:
        if kind in kinds:
            asyncio.run(b.run_stop_kinds(args.n, kind))
    for kind in PROCESS_KINDS:
        if kind in kinds and args.kills:
            asyncio.run(b.run_process(args.kills, kind))
    faults = {
        k: {"n": len(v), **{f"{s}_ms": summarize(v)[s] for s in ("median", "p99", "max")}} for k, v in b.results.items()
    }
    print(f"{'fault':<20}{'n':>5}{'median ms':>11}{'p99 ms':>9}{'max ms':>9}{'failed':>8}")
    for k, v in faults.items():
        print(
            f"{k:<20}{v['n']:>5}{v['median_ms']:>11.2f}{v['p99_ms']:>9.2f}{v['max_ms']:>9.2f}{b.failures.get(k, 0):>8}"
        )
    sched = {"daemon": _sched_name(), "module": sorted(b.module_sched), "devices": sorted(b.devices_sched)}
    print(
        f"total {time.monotonic() - t0:.0f} s; scheduling: daemon {sched['daemon']}, simulated module {', '.join(sched['module'])}"
    )
    if args.json:
        write_json(
            args.json,
            {
                "faults": faults,
                "failed": b.failures,
                "why_failed": b.why,
                "skipped": b.skipped,
                "seconds": time.monotonic() - t0,
                "scheduling": sched,
                "notes": b.notes,
            },
        )
    return 0 if not b.failures else 1


if __name__ == "__main__":
    sys.exit(main())
