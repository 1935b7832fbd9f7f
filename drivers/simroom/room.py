"""The simulated treatment room's process: patient, scanner planes, robot axes, HIFU output.

Run by :class:`~drivers.simroom.link.RoomLink` as ``python -m drivers.simroom.room --fd N``
with the validated configuration as JSON on stdin. Every frame period it applies the
commands received, moves the axes (each follows its setpoint within its speed limit: the
simplest honest axis), renders every plane for the current robot pose and target
displacement, and sends a status message and the frames. It exits when the daemon's end of
the socket closes. Every change of HIFU output is logged on stderr with its CLOCK_MONOTONIC
timestamp, so tests can measure how fast power went off.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import sys
import threading
import time

import numpy as np

from niuts_daemon import kinematics
from niuts_daemon.config import Config
from niuts_daemon.geometry import image_to_ee

from .patient import Breathing, BreathingParams
from .phantom import Phantom, PhantomParams
from .scanner import NoiseLevels, PlaneScanner
from .wire import Decoder, WireError, encode_frame, encode_json


def noise_at(cfg: Config, t: float) -> NoiseLevels:
    """The noise levels in force at room time t: the standing levels, overridden by events."""
    lv = cfg.sim.noise.model_dump()
    for ev in cfg.sim.events:
        if ev.start_s <= t < ev.start_s + ev.duration_s:
            lv[ev.factor] = ev.level
    return NoiseLevels(**lv)


def phantom_boxes(cfg: Config, home_poses: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Material boxes that the planes can see: each image's extent at home, grown by the
    breathing amplitude plus a margin for the robot's following, disjoint from each other."""
    pp = np.asarray(cfg.sim.breathing_pp_mm)
    boxes = []
    for pose, p in zip(home_poses, cfg.imaging.planes):
        w, h = p.width_px * p.spacing_mm[0], p.height_px * p.spacing_mm[1]
        corners = np.array([pose @ [a, b, 0, 1] for a in (0, w) for b in (0, h)])[:, :3]
        lo = corners.min(0) - (12.0 + pp)
        hi = corners.max(0) + (12.0 + pp)
        lo[2] = max(lo[2], 0.0)
        boxes.append((lo, hi))
    out = [boxes[0]]
    if len(boxes) == 2:  # split the second box around the first so no region is sampled twice
        (alo, ahi), (blo, bhi) = boxes
        for axis in range(3):
            if blo[axis] < alo[axis]:
                lo, hi = blo.copy(), bhi.copy()
                hi[axis] = alo[axis]
                out.append((lo, hi))
                blo = blo.copy()
                blo[axis] = alo[axis]
            if bhi[axis] > ahi[axis]:
                lo, hi = blo.copy(), bhi.copy()
                lo[axis] = ahi[axis]
                out.append((lo, hi))
                bhi = bhi.copy()
                bhi[axis] = ahi[axis]
    return [(lo, hi) for lo, hi in out if np.all(hi > lo)]


class Room:
    """The simulated world. Pure state and arithmetic; the I/O is in :func:`serve`."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        s = cfg.sim
        self.breathing = Breathing(
            BreathingParams(tuple(s.breathing_pp_mm), s.breathing_period_s, s.breathing_shape_n, s.period_jitter, seed=s.seed)
        )
        self.kin = kinematics.build(cfg.robot)
        self.joints = [j.name for j in cfg.robot.joints]
        self.home = np.asarray(cfg.robot.home, dtype=float)
        self.actual = self.home.copy()
        self.setpoint = self.home.copy()
        self.vmax = np.asarray([j.max_speed for j in cfg.robot.joints], dtype=float)
        self.enabled = {j: False for j in self.joints}
        self.power = (0.0, False)
        self.focus_offset = (0.0, 0.0, 0.0)
        self.focus_in_ee = np.asarray(cfg.robot.focus_in_ee_mm, dtype=float)
        self.image_to_ee = [image_to_ee(cfg, i) for i in range(len(cfg.imaging.planes))]
        home_pose = self.kin.forward(self.home)
        poses = [home_pose @ m for m in self.image_to_ee]
        self.target0 = (home_pose @ np.append(self.focus_in_ee, 1.0))[:3]  # tracked tissue starts at the focus
        params = PhantomParams(stone=s.stone, rib=s.rib, stone_center=tuple(self.target0), seed=s.seed)
        self.phantom = Phantom(params, phantom_boxes(cfg, poses))
        self.scanners = [
            PlaneScanner(self.phantom, p.width_px, p.height_px, tuple(p.spacing_mm), pose, seed=s.seed * 100 + i)
            for i, (p, pose) in enumerate(zip(cfg.imaging.planes, poses))
        ]
        self.seq = 0

    def apply(self, cmd: dict) -> dict | None:
        """Apply one command; return the reply for those that want one."""
        op = cmd.get("op")
        if op == "axis":
            j = cmd["joint"]
            i = self.joints.index(j)
            if "enable" in cmd:
                self.enabled[j] = bool(cmd["enable"])
                if not self.enabled[j]:
                    self.setpoint[i] = self.actual[i]
            if "setpoint" in cmd and self.enabled[j]:
                self.setpoint[i] = float(cmd["setpoint"])
        elif op == "power":
            new = (float(cmd["level"]), bool(cmd["enable"]))
            if new != self.power:
                print(json.dumps({"event": "power", "t": time.monotonic(), "level": new[0], "enable": new[1]}), file=sys.stderr, flush=True)
            self.power = new
        elif op == "focus":
            self.focus_offset = tuple(float(x) for x in cmd["offset_mm"])
        else:
            return {"id": cmd.get("id"), "ok": False, "error": f"unknown op {op!r}"}
        if "id" in cmd:
            return {"id": cmd["id"], "ok": True, "power": list(self.power), "focus": list(self.focus_offset)}
        return None

    def step(self, dt: float) -> None:
        """Move every enabled axis toward its setpoint within its speed limit."""
        err = self.setpoint - self.actual
        step = np.clip(err, -self.vmax * dt, self.vmax * dt)
        for i, j in enumerate(self.joints):
            if self.enabled[j]:
                self.actual[i] += step[i]

    def target_at(self, t: float) -> np.ndarray:
        """Ground truth: the tracked target in the base frame at room time t (s)."""
        return self.phantom.position(self.target0, self.breathing.displacement(t))[0]

    def plane_poses(self) -> list[np.ndarray]:
        """image -> base of every plane for the robot's actual pose."""
        ee = self.kin.forward(self.actual)
        return [ee @ m for m in self.image_to_ee]

    def render(self, t: float) -> tuple[np.ndarray, list[np.ndarray]]:
        """(target in base, one frame per plane) at room time t."""
        d = self.breathing.displacement(t)
        nl = noise_at(self.cfg, t)
        ee = self.kin.forward(self.actual)
        focus = (ee @ np.append(self.focus_in_ee, 1.0))[:3]
        frames = [sc.render(pose, d, t, nl, focus) for sc, pose in zip(self.scanners, self.plane_poses())]
        return self.phantom.position(self.target0, d)[0], frames

    def status(self, t_mono: float) -> dict:
        return {
            "t": t_mono,
            "axes": {j: [float(self.actual[i]), self.enabled[j]] for i, j in enumerate(self.joints)},
            "power": list(self.power),
        }


class _Renderer(threading.Thread):
    """Renders every frame period on its own thread, so the room's main thread answers the
    daemon's commands (power writes) within microseconds even while a frame is being made."""

    def __init__(self, room: Room, period: float, t_start: float, wake: socket.socket):
        super().__init__(name="room-render", daemon=True)
        self.room, self.period, self.t_start, self.wake = room, period, t_start, wake
        self.lock = threading.Lock()
        self.out: list[bytes] = []
        self.stop = threading.Event()

    def run(self) -> None:
        next_tick = time.monotonic()
        while not self.stop.is_set():
            delay = next_tick - time.monotonic()
            if delay > 0:
                self.stop.wait(delay)
                continue
            t_cap = time.monotonic()
            with self.lock:
                status = encode_json(b"S", self.room.status(t_cap))
            target, frames = self.room.render(t_cap - self.t_start)
            msg = status + b"".join(encode_frame(i, self.room.seq, t_cap, im, tuple(target)) for i, im in enumerate(frames))
            self.room.seq += 1
            with self.lock:
                self.out = [msg]  # only the newest tick: a slow reader loses frames, never gets a burst
            try:
                self.wake.send(b"x")
            except OSError:
                return
            next_tick += self.period
            if next_tick < time.monotonic():
                next_tick = time.monotonic() + self.period


def serve(sock: socket.socket, cfg: Config) -> None:
    """Run the room on a connected socket until the peer closes it.

    The main thread applies commands as soon as they arrive (select() wakes it) and moves the
    axes; the render thread makes the frames; the main thread sends them.
    """
    sys.setswitchinterval(0.0005)  # let the main thread preempt the renderer's Python glue quickly
    room = Room(cfg)
    dec = Decoder()
    sock.settimeout(1.0)  # bounds sendall() when the daemon stops reading
    wake_r, wake_w = socket.socketpair()
    t_start = time.monotonic()
    renderer = _Renderer(room, cfg.service.frame_period_s, t_start, wake_w)
    renderer.start()
    last = t_start
    try:
        while True:
            readable, _, _ = select.select([sock, wake_r], [], [], 0.005)
            now = time.monotonic()
            with renderer.lock:
                room.step(now - last)
            last = now
            if sock in readable:
                try:
                    data = sock.recv(1 << 16)
                except OSError:
                    return
                if not data:
                    return
                try:
                    for kind, obj in dec.feed(data):
                        if kind == "C":
                            with renderer.lock:
                                reply = room.apply(obj)
                            if reply is not None:
                                sock.sendall(encode_json(b"R", reply))
                except (WireError, KeyError, ValueError, TypeError) as exc:
                    print(json.dumps({"event": "bad_command", "error": str(exc)}), file=sys.stderr, flush=True)
                    return
                except OSError:
                    return
            if wake_r in readable:
                wake_r.recv(64)
                with renderer.lock:
                    out, renderer.out = renderer.out, []
                for msg in out:
                    try:
                        sock.sendall(msg)
                    except TimeoutError:
                        pass  # the daemon is not reading: this tick's frames are lost, as on a real grabber
                    except OSError:
                        return
    finally:
        renderer.stop.set()
        renderer.join(timeout=2.0)
        wake_r.close()
        wake_w.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.simroom.room")
    ap.add_argument("--fd", type=int, required=True, help="connected stream socket to the daemon")
    args = ap.parse_args(argv)
    cfg = Config.model_validate_json(sys.stdin.read())
    sock = socket.socket(fileno=args.fd)
    try:
        serve(sock, cfg)
    finally:
        sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
