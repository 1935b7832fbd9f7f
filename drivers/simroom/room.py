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
import time

import numpy as np

from niuts_daemon.config import Config
from niuts_daemon.geometry import plane_axes_in_base

from .patient import Breathing, BreathingParams
from .render import PlaneGeometry, PlaneRenderer
from .wire import Decoder, WireError, encode_frame, encode_json


class Room:
    """The simulated world. Pure state and arithmetic; the I/O is in :func:`serve`."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        s = cfg.sim
        self.breathing = Breathing(
            BreathingParams(tuple(s.breathing_pp_mm), s.breathing_period_s, s.breathing_shape_n, s.period_jitter, seed=s.seed)
        )
        self.joints = [j.name for j in cfg.robot.joints]
        self.home = np.asarray(cfg.robot.home, dtype=float)
        self.actual = self.home.copy()
        self.setpoint = self.home.copy()
        self.vmax = np.asarray([j.max_speed for j in cfg.robot.joints], dtype=float)
        self.enabled = {j: False for j in self.joints}
        self.power = (0.0, False)
        self.focus_offset = (0.0, 0.0, 0.0)
        self.planes = []
        for i, p in enumerate(cfg.imaging.planes):
            u, v, n = plane_axes_in_base(cfg, i)
            geom = PlaneGeometry(p.width_px, p.height_px, tuple(p.spacing_mm), u, v, n)
            self.planes.append(PlaneRenderer(geom, seed=s.seed * 100 + i, noise=s.speckle_noise))
        focus_home = self.home[:3] + np.asarray(cfg.robot.focus_in_ee_mm)
        self.target0 = focus_home  # the tracked tissue starts at the focus
        self.t0: float | None = None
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
        """Ground truth: the target in the base frame at room time t (s)."""
        return self.target0 + self.breathing.displacement(t)

    def render(self, t: float) -> tuple[np.ndarray, list[np.ndarray]]:
        """(target in base, one frame per plane) at room time t."""
        target = self.target_at(t)
        disp = target - self.target0
        robot = self.actual[:3] - self.home[:3]
        delta = robot - disp  # plane offset relative to the tissue, mm in base
        frames = []
        for r in self.planes:
            g = r.g
            du = float(delta @ g.u_dir) / g.spacing[0]
            dv = float(delta @ g.v_dir) / g.spacing[1]
            de = float(delta @ g.normal)
            frames.append(r.render(du, dv, de))
        return target, frames

    def status(self, t_mono: float) -> dict:
        return {
            "t": t_mono,
            "axes": {j: [float(self.actual[i]), self.enabled[j]] for i, j in enumerate(self.joints)},
            "power": list(self.power),
        }


def serve(sock: socket.socket, cfg: Config) -> None:
    """Run the room on a connected socket until the peer closes it.

    Commands are applied as soon as they arrive (select() wakes the loop), so a power write
    is answered within microseconds; frames go out every frame period, never in a burst.
    """
    room = Room(cfg)
    period = cfg.service.frame_period_s
    dec = Decoder()
    sock.settimeout(1.0)  # bounds sendall() when the daemon stops reading
    t_start = time.monotonic()
    next_tick = t_start
    last = t_start
    while True:
        readable, _, _ = select.select([sock], [], [], max(0.0, next_tick - time.monotonic()))
        if readable:
            try:
                data = sock.recv(1 << 16)
            except OSError:
                return
            if not data:
                return
            try:
                for kind, obj in dec.feed(data):
                    if kind == "C":
                        reply = room.apply(obj)
                        if reply is not None:
                            sock.sendall(encode_json(b"R", reply))
            except (WireError, KeyError, ValueError, TypeError) as exc:
                print(json.dumps({"event": "bad_command", "error": str(exc)}), file=sys.stderr, flush=True)
                return
            except OSError:
                return
        now = time.monotonic()
        room.step(now - last)
        last = now
        if now >= next_tick:
            target, frames = room.render(now - t_start)
            msgs = [encode_json(b"S", room.status(now))]
            msgs += [encode_frame(i, room.seq, now, im, tuple(target)) for i, im in enumerate(frames)]
            try:
                sock.sendall(b"".join(msgs))
            except TimeoutError:
                pass  # the daemon is not reading: this tick's frames are lost, as on a real grabber
            except OSError:
                return
            room.seq += 1
            next_tick += period
            if next_tick < time.monotonic():  # fell behind: skip ticks, never burst
                next_tick = time.monotonic() + period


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
