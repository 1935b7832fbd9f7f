"""``niuts export SESSION.h5 --plus OUT.igs.nrrd``: a session recording as PLUS sequence files,
which PLUS and 3D Slicer's Sequences module replay (and any NRRD reader opens).

One file per plane (a PLUS sequence holds one image stream): OUT for the first plane, and
``OUT`` with ``_PLANE`` before ``.igs.nrrd`` for each further one. Every frame carries
``Timestamp`` (s from the first frame), ``FrameNumber`` (the cycle), ``ImageToReferenceTransform``
(pixel indices to the robot base, mm: the calibration chain with the end-effector pose at the
frame's capture), ``ProbeToReferenceTransform``, ``TargetToReferenceTransform`` (``INVALID``
where the target was not tracked), each with its ``...Status``, and the plane's correlation.
Frames are written as recorded (MF orientation), gzip-compressed.
"""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

import numpy as np


def _mat(m: np.ndarray) -> str:
    return " ".join(f"{v:.6g}" for v in np.asarray(m, dtype=float).reshape(16))


def _outputs(out: Path, planes: list[str]) -> list[Path]:
    name = out.name
    stem = name[: -len(".igs.nrrd")] if name.endswith(".igs.nrrd") else out.stem
    return [out] + [out.with_name(f"{stem}_{p}.igs.nrrd") for p in planes[1:]]


def _poses(s: dict, cfg) -> np.ndarray:
    """(n, 4, 4) end-effector poses of the recorded cycles: the recorded pose at capture, or
    (recordings from before it was kept) the forward kinematics of the reported joints."""
    c = s["cycles"]
    n = len(c["t"])
    if "pose_00" in c:
        return np.stack([np.stack([c[f"pose_{r}{k}"] for k in range(4)], axis=-1) for r in range(4)], axis=1)
    from niuts_daemon.robot import kinematics

    kin = kinematics.build(cfg.robot)
    qs = np.stack([c[f"q_{j}"] for j in range(len(kin.joint_names))], axis=1)
    return np.stack([kin.forward(qs[i]) for i in range(n)])


def export_plus(session: str | Path, out: str | Path) -> dict:
    """Write the session's frames as PLUS sequences; returns what was written."""
    import h5py

    from niuts_daemon.config import Config
    from niuts_daemon.records.session import read_session
    from niuts_daemon.robot.chain import as_matrix, image_to_ee

    s = read_session(session)
    cfg = Config.model_validate(s["config"])
    c = s["cycles"]
    if not c or len(c["t"]) == 0:
        raise ValueError("no cycles recorded")
    poses = _poses(s, cfg)
    row_of = {int(q): i for i, q in enumerate(c["seq"])}
    files = []
    with h5py.File(session, "r") as f:
        if "frames" not in f:
            raise ValueError("no frames recorded (recording.frames_every, or a recording of numbers only)")
        for k, (plane, path) in enumerate(zip(s["planes"], _outputs(Path(out), s["planes"]), strict=True)):
            if plane not in f["frames"]:
                raise ValueError(f"no frames of plane {plane!r}")
            frames = f["frames"][plane]
            seqs = f["frames"][f"{plane}_seq"][()]
            pc = cfg.imaging.planes[k]
            sx, sy = pc.spacing_mm
            probe = as_matrix(cfg.imaging.probe_to_ee)
            pixel_to_ee = image_to_ee(cfg, k) @ np.diag([sx, sy, 1.0, 1.0])
            fields: list[str] = []
            t0 = None
            kept: list[int] = []
            for i, seq in enumerate(seqs):
                r = row_of.get(int(seq))
                if r is None or not np.all(np.isfinite(poses[r])):
                    continue  # a frame without its cycle's pose cannot be placed
                t = float(c["t"][r])
                t0 = t if t0 is None else t0
                j = len(kept)
                kept.append(i)
                target = [c[f"target_{a}"][r] for a in "xyz"]
                tgt = np.eye(4)
                tgt[:3, 3] = target
                ok_t = bool(np.all(np.isfinite(target)))
                corr = c.get(f"score_{plane}", np.full(len(c["t"]), np.nan))[r]
                pre = f"Seq_Frame{j:04d}_"
                fields += [
                    f"{pre}FrameNumber:={int(seq)}",
                    f"{pre}Timestamp:={t - t0:.6f}",
                    f"{pre}UnfilteredTimestamp:={t - t0:.6f}",
                    f"{pre}ImageToReferenceTransform:={_mat(poses[r] @ pixel_to_ee)}",
                    f"{pre}ImageToReferenceTransformStatus:=OK",
                    f"{pre}ProbeToReferenceTransform:={_mat(poses[r] @ probe)}",
                    f"{pre}ProbeToReferenceTransformStatus:=OK",
                    f"{pre}TargetToReferenceTransform:={_mat(tgt if ok_t else np.eye(4))}",
                    f"{pre}TargetToReferenceTransformStatus:={'OK' if ok_t else 'INVALID'}",
                    f"{pre}Correlation:={float(corr):.4f}" if np.isfinite(corr) else f"{pre}Correlation:=nan",
                ]
            if not kept:
                raise ValueError(f"no frame of plane {plane!r} has a recorded pose")
            data = np.ascontiguousarray(frames[kept], dtype=np.uint8)  # h5py: increasing indices
            n, h, w = data.shape
            header = [
                "NRRD0004",
                "# PLUS sequence written by niuts export",
                "type: unsigned char",
                "dimension: 3",
                "space: left-posterior-superior",
                f"sizes: {w} {h} {n}",
                f"space directions: ({sx},0,0) (0,{sy},0) none",
                "kinds: domain domain list",
                "endian: little",
                "encoding: gzip",
                "space origin: (0,0,0)",
                "UltrasoundImageOrientation:=MF",
                f"NiutsPlane:={plane}",
                *fields,
            ]
            body = gzip.compress(data.tobytes(), compresslevel=6)
            path.write_bytes(("\n".join(header) + "\n\n").encode("latin-1") + body)
            files.append({"plane": plane, "file": str(path), "frames": n})
    return {"session": str(session), "files": files}


def add_parser(sub) -> None:
    """``niuts export``."""
    p = sub.add_parser(
        "export", help="export a session recording (PLUS sequence .igs.nrrd, per-frame ImageToReference)"
    )
    p.add_argument("session", help="a session recording (.h5, from `niuts ctl record on`)")
    p.add_argument(
        "--plus", required=True, metavar="OUT.igs.nrrd", help="PLUS sequence file (further planes: OUT_PLANE.igs.nrrd)"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    """Export; print what was written as one JSON line."""
    try:
        r = export_plus(args.session, args.plus)
    except (OSError, KeyError, ValueError) as exc:
        print(f"niuts export: {args.session}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(r))
    return 0


__all__ = ["add_parser", "export_plus", "run"]
