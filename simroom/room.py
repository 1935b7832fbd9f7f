"""The simulated treatment room's process: patient, scanner planes, robot axes, HIFU output.

Run by :class:`~drivers.roomlink.link.RoomLink` as ``python -m simroom.room --fd N``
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
import multiprocessing
import os
import select
import socket
import sys
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection

import numpy as np

from drivers.roomlink.wire import Decoder, WireError, encode_frame, encode_json
from niuts_daemon.config import Config, NoiseConfig
from simroom.breast import BreastPhantom, drift_at, set_gain
from simroom.patient import Breathing, BreathingParams
from simroom.phantom import Phantom, PhantomParams
from simroom.scanner import PlaneScanner
from simroom.speckle import SpeckleFieldScanner
from simroom.truth import TruthRobot, image_to_ee, translation


def noise_at(cfg: Config, t: float, override: dict | None = None) -> NoiseConfig:
    """The noise levels in force at room time t: the standing levels, overridden by events
    (and by ``override``, the room's on-demand fault injection)."""
    lv = cfg.sim.noise.model_dump()
    for ev in cfg.sim.events:
        if ev.start_s <= t < ev.start_s + ev.duration_s:
            lv[ev.factor] = ev.level
    lv.update(override or {})
    return NoiseConfig(**lv)


def phantom_boxes(cfg: Config, home_poses: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Material boxes that the planes can see: each image's extent at home, grown by the
    breathing amplitude plus a margin for the robot's following, disjoint from each other."""
    pp = np.asarray(cfg.sim.breathing_pp_mm)
    boxes = []
    for pose, p in zip(home_poses, cfg.imaging.planes, strict=True):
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


FOLLOW_MARGIN_MM = 3.0  # how far the robot's following may lag or overshoot the target, beyond the breathing


def field_reach(cfg: Config, home_pose: np.ndarray) -> tuple[float, float, float]:
    """How far (mm) tissue that a plane sees can lie from its home image, along the home
    image's u, v and normal: the largest breathing excursion (a breath's amplitude varies up
    to 1.5 times the configured one) and drift, with the plane following the target or not."""
    pp = 1.5 * np.abs(np.asarray(cfg.sim.breathing_pp_mm, dtype=float))
    r = np.abs(home_pose[:3, :3].T) @ pp + cfg.sim.drift_mm + FOLLOW_MARGIN_MM
    return (float(r[0]), float(r[1]), float(r[2]))


def make_scanner(cfg: Config, phantom: Phantom, i: int, home_pose: np.ndarray) -> PlaneScanner:
    """The renderer of plane ``i`` that ``[sim] renderer`` names."""
    p = cfg.imaging.planes[i]
    seed = cfg.sim.seed * 100 + i
    if cfg.sim.renderer == "speckle-field":
        reach = field_reach(cfg, home_pose)
        return SpeckleFieldScanner(phantom, p.width_px, p.height_px, _vec2(p.spacing_mm), home_pose, reach, seed=seed)
    return PlaneScanner(phantom, p.width_px, p.height_px, _vec2(p.spacing_mm), home_pose, seed=seed)


def _vec3(v: Sequence[float]) -> tuple[float, float, float]:
    """A 3-vector from the configuration (whose validation fixed its length at 3)."""
    x, y, z = v
    return (x, y, z)


def _vec2(v: Sequence[float]) -> tuple[float, float]:
    """A 2-vector from the configuration (whose validation fixed its length at 2)."""
    x, y = v
    return (x, y)


class Room:
    """The simulated world. Pure state and arithmetic; the I/O is in :func:`serve`."""

    def __init__(self, cfg: Config, world: bool = True):
        self.cfg = cfg
        self.moved_mm = np.zeros(3)  # the patient's own move (the hardware room's "patient_moves"), base mm
        s = cfg.sim
        self.breathing = Breathing(
            BreathingParams(
                _vec3(s.breathing_pp_mm),
                s.breathing_period_s,
                s.breathing_shape_n,
                s.period_jitter,
                drift_mm=s.drift_mm,
                drift_period_s=s.drift_period_s,
                seed=s.seed,
            )
        )
        self.robot = TruthRobot(cfg.robot)  # the room's own forward model, not the daemon's
        self.joints = [j.name for j in cfg.robot.joints]
        self.home = np.asarray(cfg.robot.home, dtype=float)
        self.actual = self.home.copy()
        self.setpoint = self.home.copy()
        self.vmax = np.asarray([j.max_speed for j in cfg.robot.joints], dtype=float)
        self.enabled = {j: False for j in self.joints}
        self.power = (0.0, False)
        self.focus_offset: tuple[float, ...] = (0.0, 0.0, 0.0)  # as the last focus command gave it
        self.focus_in_ee = np.asarray(cfg.robot.focus_in_ee_mm, dtype=float)
        self.image_to_ee = [image_to_ee(cfg, i) for i in range(len(cfg.imaging.planes))]
        home_pose = self.robot.ee_pose(self.home)
        poses = [home_pose @ m for m in self.image_to_ee]
        self.target0 = (home_pose @ np.append(self.focus_in_ee, 1.0))[:3]  # tracked tissue starts at the focus
        self.seq = 0
        self.phantom: Phantom | None = None
        self.scanners: list[PlaneScanner] = []
        if not world:  # the room's device process: axes, power and focus only
            return
        if s.phantom == "breast":
            self.phantom = BreastPhantom(s.breast, seed=s.seed)
            self.scanners = [make_scanner(cfg, self.phantom, i, pose) for i, pose in enumerate(poses)]
            at_lesion = translation(s.breast.lesion_center_mm)  # the beam upright, its focus on the lesion
            for sc, m in zip(self.scanners, self.image_to_ee, strict=True):
                set_gain(sc, at_lesion @ m)
            return
        params = PhantomParams(stone=s.stone, rib=s.rib, stone_center=tuple(self.target0), seed=s.seed)
        self.phantom = Phantom(params, phantom_boxes(cfg, poses))
        self.scanners = [make_scanner(cfg, self.phantom, i, pose) for i, pose in enumerate(poses)]

    def world_phantom(self) -> Phantom:
        """The phantom; only a room made with ``world=True`` has one (the device process's has none)."""
        if self.phantom is None:
            raise RuntimeError("this room has no world: it was made with world=False")
        return self.phantom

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
                print(
                    json.dumps({"event": "power", "t": time.monotonic(), "level": new[0], "enable": new[1]}),
                    file=sys.stderr,
                    flush=True,
                )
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

    def displacement(self, t: float) -> np.ndarray:
        """The patient's displacement at room time t (s): the breathing, and the breast's drift."""
        d = self.breathing.displacement(t) + self.moved_mm
        if self.cfg.sim.phantom == "breast":
            d = d + drift_at(self.cfg.sim.breast, t)
        return d

    def lesion_at(self, t: float) -> dict | None:
        """Ground truth of the breast's lesion at room time t: centre (moved), semi-axes, yaw; None for the kidney."""
        if self.cfg.sim.phantom != "breast":
            return None
        b = self.cfg.sim.breast
        c = np.asarray(b.lesion_center_mm, dtype=float) + self.displacement(t)
        return {
            "center_mm": [round(float(x), 4) for x in c],
            "semi_axes_mm": list(b.lesion_semi_axes_mm),
            "yaw_deg": b.lesion_yaw_deg,
        }

    def target_at(self, t: float) -> np.ndarray:
        """Ground truth: the tracked target in the base frame at room time t (s)."""
        return self.world_phantom().position(self.target0, self.displacement(t))[0]

    def plane_poses(self) -> list[np.ndarray]:
        """image -> base of every plane for the robot's actual pose."""
        ee = self.robot.ee_pose(self.actual)
        return [ee @ m for m in self.image_to_ee]

    def render(self, t: float, override: dict | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
        """(target in base, one frame per plane) at room time t; ``override`` holds the noise
        factors an injected fault sets, and ``moved_mm``, the patient's own move."""
        override = dict(override or {})
        moved = override.pop("moved_mm", None)
        if moved is not None:
            self.moved_mm = np.asarray(moved, dtype=float)
        d = self.displacement(t)
        nl = noise_at(self.cfg, t, override)
        ee = self.robot.ee_pose(self.actual)
        focus = (ee @ np.append(self.focus_in_ee, 1.0))[:3]
        frames = [sc.render(pose, d, t, nl, focus) for sc, pose in zip(self.scanners, self.plane_poses(), strict=True)]
        return self.world_phantom().position(self.target0, d)[0], frames

    def status(self, t_mono: float) -> dict:
        """The status message: the time, every axis's position and enable, the output."""
        return {
            "t": t_mono,
            "axes": {j: [float(self.actual[i]), self.enabled[j]] for i, j in enumerate(self.joints)},
            "power": list(self.power),
        }


def _as_a_scanner(fifo: int = 0) -> str:
    """The renderer stands for the scanner, a machine of its own: here it is one process among
    the room's devices and the daemon on the same cores, so it must not take more than one core
    nor run above them. OpenCV's thread pool would spread each frame's remap and blur over both
    cores at once (a second thread at 15 % of a core, measured at 30 frames/s), and a renderer
    started under ``chrt -f`` (the room's devices at SCHED_FIFO) inherits the policy and, at the
    devices' priority, holds them up for a whole frame; so it runs at ``[sim] render_fifo``
    (SCHED_FIFO at that priority, below the daemon's) or, 0, at normal scheduling. Returns the
    scheduling it got."""
    import cv2

    cv2.setNumThreads(1)
    try:
        if fifo > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
            return f"fifo {fifo}"
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return "other"
    except (AttributeError, OSError) as exc:  # not Linux, or not allowed: it runs as it was started
        return f"as started ({exc})"


def render_worker(cfg_json: str, conn) -> None:
    """The renderer's own process: frames for (room time, axis positions) requests.

    Rendering is numpy work that holds the GIL for milliseconds at a time; in a process of
    its own it can never delay the room's answers to the daemon (a power write's read-back).
    """
    cfg = Config.model_validate_json(cfg_json)
    _as_a_scanner(cfg.sim.render_fifo)
    room = Room(cfg)
    # Every layer of every speckle field before "ready": a frame must never wait for one. Built
    # lazily (those nearest home first, the rest in the idle time between requests), the frame
    # 1 s into following needed 18 layers of the lateral plane that were not there yet (the
    # robot carries the abdominal wall across the plane as far as the breathing carries the
    # target): that frame took 0.86 s, the target moved 11 mm meanwhile and the daemon lost it
    # in both planes; and every idle build (27-35 ms) delayed the next request by up to a frame.
    for sc in room.scanners:
        if isinstance(sc, SpeckleFieldScanner):
            sc.build_all()
    conn.send(("ready",))
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        _, t_rel, t_cap, q, *extra = req
        room.actual = np.asarray(q, dtype=float)
        target, frames = room.render(t_rel, extra[0] if extra else None)
        try:
            conn.send(("frames", t_cap, tuple(float(x) for x in target), frames))
        except (BrokenPipeError, OSError):  # the room is gone (shut down): so are we
            return


def serve(sock: socket.socket, cfg: Config) -> None:
    """Run the room on a connected socket until the peer closes it.

    This process applies the daemon's commands as soon as they arrive (select() wakes it),
    moves the axes, and every frame period asks the render worker for the frames of the
    current pose, forwarding them when they come. A tick is skipped, never queued, while
    the worker is still busy: frames are lost, as on a real grabber, never sent in a burst.
    """
    room = Room(cfg, world=False)
    dec = Decoder()
    # Non-blocking, with an outgoing buffer: a message goes out whole or not at all. (A
    # sendall() with a timeout, when the daemon stopped reading for a second, left half a
    # message in the stream, and the daemon then read garbage lengths.)
    sock.setblocking(False)
    out = bytearray()
    ctx = multiprocessing.get_context("spawn")
    mine, theirs = ctx.Pipe()
    worker = ctx.Process(target=render_worker, args=(cfg.model_dump_json(), theirs), name="room-render", daemon=True)
    worker.start()
    theirs.close()

    def flush() -> bool:
        try:
            while out:
                n = sock.send(out)
                del out[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            return False
        return True

    try:
        if mine.recv()[0] != "ready":
            return
        period = cfg.service.frame_period_s
        waitable: list[socket.socket | Connection] = [sock, mine]
        t_start = time.monotonic()
        next_tick = t_start
        last = t_start
        busy = False
        while True:
            timeout = max(0.0, next_tick - time.monotonic()) if not busy else 0.005
            readable, writable, _ = select.select(waitable, [sock] if out else [], [], timeout)
            now = time.monotonic()
            room.step(now - last)
            last = now
            if writable and not flush():
                return
            if sock in readable:
                try:
                    data = sock.recv(1 << 16)
                except (BlockingIOError, InterruptedError):
                    data = None
                except OSError:
                    return
                if data is not None and not data:
                    return
                try:
                    for kind, obj in dec.feed(data or b""):
                        if kind == "C" and isinstance(obj, dict):  # the decoder gives "C" as a JSON object
                            reply = room.apply(obj)
                            if reply is not None:
                                out.extend(encode_json(b"R", reply))  # replies are never dropped
                except (WireError, KeyError, ValueError, TypeError) as exc:
                    print(json.dumps({"event": "bad_command", "error": str(exc)}), file=sys.stderr, flush=True)
                    return
                if not flush():
                    return
            if mine in readable:
                try:
                    _, t_cap, target, frames = mine.recv()
                except (EOFError, OSError):
                    return
                busy = False
                if len(out) > (1 << 20):
                    pass  # the daemon is not reading: this tick's frames are lost, as on a real grabber
                else:
                    out.extend(
                        encode_json(b"S", room.status(t_cap))
                        + b"".join(encode_frame(i, room.seq, t_cap, im, target) for i, im in enumerate(frames))
                    )
                    room.seq += 1
                if not flush():
                    return
            now = time.monotonic()
            if now >= next_tick:
                if not busy:
                    mine.send(("render", now - t_start, now, room.actual.tolist()))
                    busy = True
                next_tick += period
                if next_tick < now:  # fell behind: skip ticks, never burst
                    next_tick = now + period
    finally:
        try:
            mine.send(None)
        except OSError:
            pass
        mine.close()
        worker.join(timeout=2.0)
        if worker.is_alive():
            worker.kill()


def main(argv: list[str] | None = None) -> int:
    """The room process (``python -m simroom.room --fd N``, the configuration as JSON on stdin)."""
    ap = argparse.ArgumentParser(prog="python -m simroom.room")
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
