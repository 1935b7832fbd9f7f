"""The service's side of the operator's live views: after each cycle, one snapshot on the
shared-memory board (:mod:`niuts_daemon.snapshot`), read by the views' own processes, the
OpenIGTLink server for 3D Slicer (``[streaming]``) and the read-only web page (``[web]``).

The views can never command anything: they get the board's file, read-only, and no handle to
the control socket, the devices or the service. They are started at the lowest priority
(nice 10), so that on a 2-core machine they take what the cycle leaves; a view that falls
behind drops snapshots.

A snapshot (JSON, plus each plane's image)::

    seq, t (CLOCK_MONOTONIC), t_capture, mode, faults, power (as read back, or unknown),
    verdict (why power is off), servo_error_mm, limit_mm, true_error_mm, cycle_ms, tracking,
    following, plan (name, spot), planes: [{name, state, correlation, match_px, box_px,
    spacing_mm, image_to_reference (4x4, pixel indices -> base mm), focus_px}],
    transforms: {ProbeToReference, TargetToReference, FocusToReference, SpotNToReference}
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import structlog

from niuts_daemon.operator.readback import power_status
from niuts_daemon.robot.chain import as_matrix, image_to_ee
from niuts_daemon.snapshot import Board, finite

log = structlog.get_logger("live")


def _translation(p) -> list | None:
    if p is None or not np.all(np.isfinite(p)):
        return None
    m = np.eye(4)
    m[:3, 3] = np.asarray(p, dtype=float)
    return m.tolist()


def snapshot_of(svc, out) -> tuple[dict, list]:
    """The snapshot of one cycle outcome: (meta, images). Pure reads of the service's state."""
    cfg = svc.cfg
    cyc = svc.cycle
    est = out.estimate
    base_from_ee = out.base_from_ee if out.base_from_ee is not None else svc.kin.forward(np.asarray(out.q))
    focus = np.asarray(est.focus_mm, dtype=float) if est is not None else None
    planes, images = [], []
    trk = cyc.tracking  # each plane's template as locate reads it, once there is one for every plane
    tpls = tuple(trk.template(i) for i in range(len(cfg.imaging.planes))) if trk.ready else ()
    for i, p in enumerate(cfg.imaging.planes):
        tr = out.planes[i] if i < len(out.planes) else None
        f = out.frames[i] if i < len(out.frames) else None
        sx, sy = p.spacing_mm
        m = base_from_ee @ image_to_ee(cfg, i) @ np.diag([sx, sy, 1.0, 1.0])  # pixel indices -> base mm
        centre = tr.center(tpls[i]) if tr is not None and i < len(tpls) and tr.pos is not None else None
        box = None
        if centre is not None:
            w, h = tpls[i].size
            box = [centre[0] - w / 2.0, centre[1] - h / 2.0, float(w), float(h)]
        focus_px = None
        if focus is not None:
            u, v, d, _ = np.linalg.solve(m, np.append(focus, 1.0))
            focus_px = [finite(u), finite(v), finite(d * 1.0)]  # d: out of the plane, mm
        planes.append(
            {
                "name": p.name,
                "state": getattr(tr.state, "value", str(tr.state)) if tr is not None else "idle",
                "correlation": finite(tr.score) if tr is not None else None,
                "match_px": [finite(centre[0]), finite(centre[1])] if centre is not None else None,
                "box_px": box,
                "spacing_mm": [sx, sy],
                "frame_seq": f.seq if f is not None else None,
                "image_to_reference": m.tolist(),
                "focus_px": focus_px,
            }
        )
        images.append(f.image if f is not None else None)
    # the estimate's target is the aimed spot while a plan runs: the tracked target is that less the aim
    aimed = est.target_mm if est is not None else None
    target = None if aimed is None else np.asarray(aimed, dtype=float) - _aim_of(svc)
    transforms = {
        "ProbeToReference": (base_from_ee @ as_matrix(cfg.imaging.probe_to_ee)).tolist(),
        "TargetToReference": _translation(target),
        "FocusToReference": _translation(focus),
    }
    plan = svc.ops.plan
    run = svc.controls.absolute  # an absolute plan's spots are where they are, in the base frame
    if plan is not None:
        for k, spot in enumerate(plan.spots):
            at = None if target is None else target + np.asarray(spot["offset_mm"], dtype=float)
            transforms[f"Spot{k + 1}ToReference"] = _translation(at)
    elif run is not None:
        for k, sp in enumerate(run.plan.spots):
            transforms[f"Spot{k + 1}ToReference"] = _translation(np.asarray(sp.focus_mm, dtype=float))
    meta = {
        "seq": out.seq,
        "t": out.t_end,
        "t_capture": min((f.t_capture for f in out.frames), default=None),
        "mode": svc.supervisor.mode.value,
        "faults": dict(svc.supervisor.faults),
        "power": power_status(svc.power),
        "verdict": list(out.verdict.reasons),
        "servo_error_mm": finite(est.error_norm) if est is not None else None,
        "limit_mm": cfg.target.limit_mm,
        "true_error_mm": finite(out.true_error_mm),
        # the simulator's ground truth of the target at capture (real sources have none)
        "truth_mm": next((list(f.truth_mm) for f in out.frames if f.truth_mm is not None), None),
        "cycle_ms": finite(out.cycle_ms),
        "tracking": svc.controls.tracking,
        "following": svc.controls.following,
        "plan": {"name": plan.name, "spot": plan.index, "spots": len(plan.spots)}
        if plan is not None
        else ({"name": run.name, "spot": run.executor.spot, "spots": len(run.plan.spots)} if run is not None else None),
        "planes": planes,
        "transforms": transforms,
    }
    return meta, images


def _aim_of(svc) -> np.ndarray:
    """The aim offset of this cycle (read before the plan moves on to its next spot)."""
    off = svc.controls.aim_offset_mm
    return np.zeros(3) if off is None else np.asarray(off, dtype=float)


class LiveViews:
    """The board and the views' processes of one service run."""

    def __init__(self, svc):
        self.svc = svc
        self.board: Board | None = None
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.published = 0
        self.failed: str | None = None

    @staticmethod
    def wanted(cfg) -> bool:
        """Whether any view is configured (without one, nothing is published)."""
        return cfg.streaming.enabled or cfg.web.enabled

    def start(self) -> None:
        """Create the board and start the configured views' processes."""
        cfg = self.svc.cfg
        shapes = [(p.height_px, p.width_px) for p in cfg.imaging.planes]
        where = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
        self.board = Board(where / f"niuts-live-{os.getpid()}", shapes, create=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if cfg.streaming.enabled:
            s = cfg.streaming
            cmd = ["-m", "niuts_daemon.streaming", "--board", str(self.board.path), "--host", s.host]
            self._spawn("streaming", [*cmd, "--port", str(s.port)], env)
        if cfg.web.enabled:
            w = cfg.web
            cmd = ["-m", "niuts_daemon.web", "--board", str(self.board.path), "--host", w.host, "--port", str(w.port)]
            if w.socket:
                cmd += ["--socket", w.socket, "--group", w.group or ""]
            self._spawn("web", cmd, env)

    def _spawn(self, name: str, args: list[str], env: dict) -> None:
        if self.board is None:  # start creates the board before it spawns any view
            raise RuntimeError("live view spawned before its board was created")
        # the view lowers its own priority (nice 10); its stdin is a pipe only this process holds
        # the write end of: it reads end of file, and stops, when this process ends however it
        # ends (SIGKILL too: niuts_daemon.parent_watch)
        proc = subprocess.Popen([sys.executable, *args, "--exit-with-parent"], env=env, stdin=subprocess.PIPE)
        self.procs.append((name, proc))
        log.info("live_view_started", view=name, pid=proc.pid, board=str(self.board.path))

    def publish(self, out) -> None:
        """After a cycle: its snapshot on the board. Never raises into the cycle."""
        if self.board is None or self.failed is not None:
            return
        try:
            meta, images = snapshot_of(self.svc, out)
            self.board.publish(meta, images)
            self.published += 1
        except Exception as exc:  # the views stop updating; the treatment goes on
            self.failed = repr(exc)
            log.error("live_snapshot_failed", error=self.failed)

    def close(self) -> None:
        """Stop the views (SIGTERM, then SIGKILL after 2 s) and remove the board."""
        for _, proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
            if proc.stdin is not None:
                proc.stdin.close()
        t_end = time.monotonic() + 2.0
        for name, proc in self.procs:
            try:
                proc.wait(timeout=max(0.05, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                log.error("live_view_killed", view=name)
        self.procs = []
        if self.board is not None:
            self.board.close(unlink=True)
            self.board = None


__all__ = ["LiveViews", "snapshot_of"]
