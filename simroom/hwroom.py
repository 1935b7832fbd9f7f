"""The simulated treatment room as its own process, every device on its real transport.

    niuts sim room [--config FILE] [--dir DIR] [--faults FILE]

* the CiA 402 drives (every joint but the RS-232 one) behind a simulated slcan USB-CAN adapter
  on a pty; on a simulated Applied Motion SCL drive on a pty (the RS-232 axis): the last joint,
  or for the 5-DOF robot its J1, the rotation of the whole mechanism (Tang et al.), in degrees;
* the HIFU focus input (framed UART protocol) on a pty;
* the HIFU output module as a Modbus TCP server on 127.0.0.1 (register map, read-back, host
  watchdog), logging every change of its outputs;
* the probes' B-mode images, rendered for the robot's actual pose (the drives' positions) and
  the breathing target, served over OpenIGTLink (IMAGE messages, one device name per plane)
  on 127.0.0.1.

It writes ``DIR/daemon.toml`` (a daemon configuration that uses exactly these devices) and
``DIR/room.json`` (the device paths and ports), prints the latter as one JSON line, and keeps
``DIR/truth.jsonl``: per frame, the target's and the focus's true positions and the output's
state and the joints, so that a test can check from the room's side that nothing was irradiated off target
(with the breast phantom, ``[sim] phantom = "breast"``, a first line gives the lesion's shape,
``{"phantom": "breast", "lesion": {"center_mm", "semi_axes_mm", "yaw_deg"}}``, and every frame its
centre now, ``lesion_center``: where the drift took it).

Faults, on demand (one per line on stdin) or from a timed list (``--faults FILE``: JSON, a
list of ``{"at_s": T, "fault": NAME, "arg": ..}``; times from the room's start)::

    contact_loss S      the probes lose contact (NF6) for S seconds
    freeze S            the image stream repeats one frame for S seconds
    cable_pull S        the imaging link drops (connections closed, no frames) for S seconds
    drive_fault JOINT   the joint's drive faults (CiA 402: EMCY and fault state; SCL: alarm)
    heartbeat_lost JOINT   a CiA 402 drive's heartbeat stops (until "heartbeat_ok JOINT")
    serial_silent S     the SCL drive answers nothing for S seconds
    modbus_fail on|off  the output module refuses writes
    modbus_silent on|off   the output module answers nothing (its cable is pulled)
    patient_moves X,Y,Z[,S]   the patient moves by (X, Y, Z) mm in the base frame, over S seconds (default 1)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from niuts_daemon.config import Config, load_or_report

COUNTS_PER_MM = 1500.83  # Table 2's linear axes
SCL_STEPS_PER_MM = 1000.0
#: the RS-232 drive's steps per degree for the 5-DOF robot's J1: its 20000 steps a turn, so that
#: J1's 1200 deg/s (Table 2's 200 r/min) is within the drive's 3.4 rev/s
SCL_STEPS_PER_DEG = 20000.0 / 360.0


class ImageServer:
    """OpenIGTLink IMAGE messages to every connected client (pyigtl packs them)."""

    def __init__(self):
        self.writers: set[asyncio.StreamWriter] = set()
        self.server = None
        self.port = None
        self.pulled_until = 0.0

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]

    async def _client(self, reader, writer) -> None:
        if time.monotonic() < self.pulled_until:
            writer.close()
            return
        self.writers.add(writer)
        try:
            while await reader.read(4096):  # clients send nothing we need (GET_ / STT_ are ignored)
                pass
        except (ConnectionError, OSError):
            pass
        finally:
            self.writers.discard(writer)
            writer.close()

    def pull(self, seconds: float) -> None:
        self.pulled_until = time.monotonic() + seconds
        for w in list(self.writers):
            w.close()
        self.writers.clear()

    def send(self, messages: bytes) -> None:
        if time.monotonic() < self.pulled_until:
            return
        for w in list(self.writers):
            if w.transport.get_write_buffer_size() > 4 * len(messages):
                continue  # a client that does not read loses frames, as from a real grabber
            w.write(messages)

    async def close(self) -> None:
        for w in list(self.writers):
            w.close()
        if self.server is not None:
            self.server.close()


class HardwareRoom:
    """The treatment room's devices on their real transports, the renderer, the truth log and the faults."""

    def __init__(self, cfg: Config, workdir: Path, faults: list[dict] | None = None):
        self.cfg = cfg
        self.dir = workdir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.faults = sorted(faults or [], key=lambda f: f["at_s"])
        self.joints = [j.name for j in cfg.robot.joints]
        self.override: dict = {}
        self.override_until = 0.0
        self.moves: list[tuple[float, float, np.ndarray]] = []  # patient_moves: (start, seconds, mm)
        self.freeze_until = 0.0
        self.last_messages = b""
        self.t_start = time.monotonic()

    # -- start the devices ----------------------------------------------------------------
    async def start(self) -> dict:
        """Start every device and the renderer; write daemon.toml and room.json; return the device info."""
        import can
        import canopen

        from simroom.devices.cia402_drive import SimCia402Drive
        from simroom.devices.focus_uart import SimFocusUart
        from simroom.devices.modbus_module import OutputModule, SimModbusModule
        from simroom.devices.scl_drive import SimSclDrive
        from simroom.devices.slcan_bridge import SlcanBridge
        from simroom.room import Room

        self.room = Room(self.cfg, world=False)
        home = np.asarray(self.cfg.robot.home, dtype=float)
        chan = f"niuts-room-{os.getpid()}"
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=chan)
        self.cia: dict[str, SimCia402Drive] = {}
        rotary = self.cfg.robot.model == "five_dof_parallel"
        self.scl_joint = "J1" if rotary else self.joints[-1]
        self.scl_steps = SCL_STEPS_PER_DEG if rotary else SCL_STEPS_PER_MM
        for k, j in enumerate(self.joints):
            if j != self.scl_joint:
                node = 2 + len(self.cia)
                self.cia[j] = SimCia402Drive(self.net, node, position=int(round(home[k] * COUNTS_PER_MM))).start()
        self.adapter_bus = can.Bus(interface="virtual", channel=chan)
        self.bridge = SlcanBridge(self.adapter_bus).start()
        k = self.joints.index(self.scl_joint)
        self.scl = SimSclDrive(position_steps=int(round(home[k] * self.scl_steps))).start()
        self.focus = SimFocusUart().start()
        self.module_log = self.dir / "module.jsonl"
        self.module = OutputModule(log_path=str(self.module_log))
        self.modbus = await SimModbusModule(self.module).start()
        self.images = ImageServer()
        await self.images.start()
        ctx = multiprocessing.get_context("spawn")
        self.pipe, theirs = ctx.Pipe()
        from simroom.room import render_worker

        self.worker = ctx.Process(
            target=render_worker, args=(self.cfg.model_dump_json(), theirs), name="room-render", daemon=True
        )
        self.worker.start()
        theirs.close()
        loop = asyncio.get_running_loop()
        ready = await loop.run_in_executor(None, self.pipe.recv)
        assert ready[0] == "ready"
        self.truth = open(self.dir / "truth.jsonl", "w", buffering=1)
        lesion = self.room.lesion_at(0.0)
        if lesion is not None:  # the breast phantom's lesion, as configured: the first line
            self.truth.write(json.dumps({"t": time.monotonic(), "phantom": "breast", "lesion": lesion}) + "\n")
        self.info = {
            "slcan": self.bridge.path,
            "cia402_nodes": {j: d.node.id for j, d in self.cia.items()},
            "scl": self.scl.path,
            "scl_joint": self.scl_joint,
            "focus_uart": self.focus.path,
            "modbus": {"host": "127.0.0.1", "port": self.modbus.port},
            "igtl": {"host": "127.0.0.1", "port": self.images.port},
            "config": str(self.dir / "daemon.toml"),
            "module_log": str(self.module_log),
            "truth": str(self.dir / "truth.jsonl"),
            "control_socket": str(self.dir / "control.sock"),
            "pid": os.getpid(),
        }
        self.write_daemon_config()
        (self.dir / "room.json").write_text(json.dumps(self.info, indent=1))
        self.t_start = time.monotonic()
        return self.info

    def daemon_config(self) -> dict:
        """The configuration of a daemon that drives exactly this room's devices."""
        d = json.loads(self.cfg.model_dump_json())
        for p in d["imaging"]["planes"]:
            # the room stamps each IMAGE with this host's CLOCK_MONOTONIC at acquisition
            p["source"] = {
                "backend": "igtl",
                "host": "127.0.0.1",
                "port": self.images.port,
                "device_name": p["name"],
                "clock": "sender",
            }
        bus = {"interface": "slcan", "channel": self.bridge.path, "options": {"sleep_after_open": 0}}
        axes = {a["joint"]: a for a in d["motion"]["axes"]}
        for j, drive in self.cia.items():
            axes[j]["drive"] = {
                "backend": "cia402",
                "bus": bus,
                "node_id": drive.node.id,
                "counts_per_unit": COUNTS_PER_MM,
            }
        axes[self.scl_joint]["drive"] = {
            "backend": "scl",
            "port": self.scl.path,
            "steps_per_unit": self.scl_steps,
            "max_accel": 500.0,
        }
        axes[self.scl_joint]["max_status_age_ms"] = 150.0
        d["motion"]["axes"] = [axes[j] for j in self.joints]
        d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": self.modbus.port}
        d["focus"]["driver"] = {"backend": "uart", "port": self.focus.path}
        d["control"]["socket"] = str(self.dir / "control.sock")
        d["service"]["treatment_records"] = str(self.dir / "records")
        d["service"]["auto_track"] = False
        d["service"]["auto_follow"] = False
        d["recording"]["directory"] = str(self.dir / "recordings")
        return _drop_none(d)

    def write_daemon_config(self) -> None:
        """Write DIR/daemon.toml for a daemon on exactly these devices."""
        import tomli_w

        text = tomli_w.dumps(self.daemon_config())
        (self.dir / "daemon.toml").write_text(
            "# Written by `niuts sim room`: a daemon for this room's devices.\n" + text
        )

    # -- the room's clock -------------------------------------------------------------------
    def joints_now(self) -> np.ndarray:
        """The joints' actual values, from the simulated drives."""
        q = []
        for j in self.joints:
            if j in self.cia:
                q.append(self.cia[j].position / COUNTS_PER_MM)
            else:
                q.append(self.scl.position / self.scl_steps)
        return np.asarray(q, dtype=float)

    async def run(self, stop: asyncio.Event) -> None:
        """Every frame period: render for the drives' pose, serve the images, log the truth, until ``stop``."""
        import pyigtl

        loop = asyncio.get_running_loop()
        period = self.cfg.service.frame_period_s
        next_tick = time.monotonic()
        planes = [p.name for p in self.cfg.imaging.planes]
        faults = list(self.faults)
        while not stop.is_set():
            now = time.monotonic()
            while faults and now - self.t_start >= faults[0]["at_s"]:
                f = faults.pop(0)
                self.inject(f["fault"], f.get("arg"))
            if now >= self.override_until:
                self.override = {}
            q = self.joints_now()
            self.module.check_watchdog(now)
            if now < self.freeze_until and self.last_messages:
                messages = self.last_messages
                target = None
            else:
                override = dict(self.override)
                if self.moves:  # the patient's own move so far, in the renderer and in the truth
                    moved = sum((v * min(max((now - t0) / s, 0.0), 1.0) for t0, s, v in self.moves), np.zeros(3))
                    self.room.moved_mm = moved
                    override["moved_mm"] = moved.tolist()
                self.pipe.send(("render", now - self.t_start, now, q.tolist(), override))
                _, t_cap, target, frames = await loop.run_in_executor(None, self.pipe.recv)
                messages = b"".join(
                    pyigtl.ImageMessage(img[None], device_name=name, timestamp=t_cap).pack()
                    for name, img in zip(planes, frames, strict=True)
                )
                self.last_messages = messages
            self.images.send(messages)
            focus = self.room.robot.focus(q)
            m = self.module
            lesion = self.room.lesion_at(now - self.t_start)
            self.truth.write(
                json.dumps(
                    {
                        "t": now,
                        **({} if lesion is None else {"lesion_center": lesion["center_mm"]}),
                        "target": None if target is None else [round(x, 4) for x in target],
                        "focus": [round(float(x), 4) for x in focus],
                        "q": [round(float(x), 5) for x in q],  # the joints: the planes' true poses follow from them
                        "level": m.level,
                        "enable": m.enable,
                        "override": self.override or None,
                    }
                )
                + "\n"
            )
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic() + period  # fell behind: skip, never burst
                delay = period
            try:
                await asyncio.wait_for(stop.wait(), max(0.0, delay))
            except TimeoutError:
                pass

    # -- faults -----------------------------------------------------------------------------
    def inject(self, fault: str, arg=None) -> dict:
        """Inject a named fault now (see the module docstring); ValueError for an unknown one."""
        now = time.monotonic()
        t = {"t": now, "fault": fault, "arg": arg}
        if fault == "contact_loss":
            self.override = {"nf6": 1.0}
            self.override_until = now + float(arg or 1.0)
        elif fault == "freeze":
            self.freeze_until = now + float(arg or 1.0)
        elif fault == "cable_pull":
            self.images.pull(float(arg or 1.0))
        elif fault == "drive_fault":
            j = arg or self.joints[0]
            if j in self.cia:
                self.cia[j].inject_fault()
            elif j == self.scl_joint:
                self.scl.alarm()
            else:
                raise ValueError(f"no joint {j!r}; joints {self.joints}")
        elif fault in ("heartbeat_lost", "heartbeat_ok"):
            j = arg or self.joints[0]
            if j not in self.cia:
                raise ValueError(f"{j!r} is not a CiA 402 joint ({list(self.cia)})")
            self.cia[j].mute_heartbeat(fault == "heartbeat_lost")
        elif fault == "serial_silent":
            self.scl.mode = "silent"
            asyncio.get_running_loop().call_later(float(arg or 1.0), setattr, self.scl, "mode", "ok")
        elif fault == "modbus_fail":
            self.module.fail_writes = arg != "off"
        elif fault == "modbus_silent":
            self.module.silent = arg != "off"
        elif fault == "patient_moves":
            try:
                vals = [float(v) for v in str(arg).split(",")]
            except ValueError:
                vals = []
            if len(vals) not in (3, 4) or not all(np.isfinite(vals)) or (len(vals) == 4 and vals[3] <= 0):
                raise ValueError(f"patient_moves takes X,Y,Z[,S] (mm, seconds > 0), not {arg!r}")
            self.moves.append((now, vals[3] if len(vals) == 4 else 1.0, np.asarray(vals[:3])))
        else:
            raise ValueError(f"unknown fault {fault!r}")
        print(json.dumps({"injected": fault, "arg": arg, "t": now}), flush=True)
        self.truth.write(json.dumps({"t": now, "fault": fault, "arg": arg}) + "\n")
        return t

    async def close(self) -> None:
        """Stop the renderer and every device."""
        try:
            self.pipe.send(None)
        except OSError:
            pass
        self.worker.join(timeout=2)
        if self.worker.is_alive():
            self.worker.kill()
        await self.images.close()
        await self.modbus.stop()
        for d in self.cia.values():
            d.stop()
        self.scl.close()
        self.focus.close()
        self.bridge.close()
        self.adapter_bus.shutdown()
        self.net.disconnect()
        self.truth.close()


def _drop_none(d):
    if isinstance(d, dict):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_drop_none(v) for v in d]
    return d


#: how long a device's thread waits, at most, for the interpreter lock that the room's frame loop
#: holds: a simulated device stands for hardware with a processor of its own. At Python's
#: default 5 ms, 4 device threads beside a busy loop ran up to 26 ms late (p99 15 ms;
#: ``bench/device_wake.py``): the drives' 10 ms heartbeats reached the daemon 25-29 ms old and
#: the SCL drive missed its 14.5 ms reply deadline. At 0.5 ms: p99 1.9 ms, max 4.9 ms.
ROOM_SWITCH_INTERVAL_S = 0.0005


async def serve(cfg: Config, workdir: Path, faults: list[dict]) -> int:
    sys.setswitchinterval(ROOM_SWITCH_INTERVAL_S)
    room = HardwareRoom(cfg, workdir, faults)
    info = await room.start()
    print(json.dumps(info), flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for s in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(s, stop.set)

    def command() -> None:
        line = sys.stdin.readline()
        if not line:
            loop.remove_reader(sys.stdin.fileno())  # stdin closed: run on until a signal
            return
        parts = line.split()
        if not parts:
            return
        if parts[0] == "quit":
            stop.set()
            return
        try:
            room.inject(parts[0], parts[1] if len(parts) > 1 else None)
        except (ValueError, TypeError) as exc:
            print(json.dumps({"error": str(exc)}), flush=True)

    if not sys.stdin.closed and sys.stdin.readable():
        try:
            loop.add_reader(sys.stdin.fileno(), command)
        except (ValueError, OSError, PermissionError):
            pass
    try:
        await room.run(stop)
    finally:
        await room.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``niuts sim room`` as a module (``python -m simroom.hwroom``)."""
    ap = argparse.ArgumentParser(
        prog="niuts sim room", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", help="room configuration (patient, probes, robot); default the built-in one")
    ap.add_argument("--dir", default="niuts-room", help="where daemon.toml, room.json, truth.jsonl and the logs go")
    ap.add_argument("--faults", help="timed faults: a JSON list of {at_s, fault, arg}")
    args = ap.parse_args(argv)
    return run_args(args)


def run_args(args) -> int:
    cfg = load_or_report(args.config, "niuts sim room")
    if cfg is None:
        return 2
    faults = []
    if args.faults:
        try:
            faults = json.loads(Path(args.faults).read_text())
            assert isinstance(faults, list) and all(
                isinstance(f, dict) and "at_s" in f and "fault" in f for f in faults
            )
        except (OSError, ValueError, AssertionError) as exc:
            print(
                f"niuts sim room: {args.faults}: a fault list is a JSON list of {{at_s, fault, arg}} ({exc})",
                file=sys.stderr,
            )
            return 2
    return asyncio.run(serve(cfg, Path(args.dir), faults))


if __name__ == "__main__":
    sys.exit(main())

__all__ = ["HardwareRoom", "main"]
