"""``niuts volume build|compare``, ``niuts segment``, ``niuts plan make|evaluate``: the breast workflow.

Each handler imports its machinery when it runs, so building the ``niuts`` parser stays cheap.
Bad input (a missing file, a device set without VolumeReconstruction, a broken transform chain)
exits 2 with a message naming the file and what was wrong.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _fail(msg: str) -> int:
    print(f"niuts: {msg}", file=sys.stderr)
    return 2


def _volume_build(args: argparse.Namespace) -> int:
    from niuts_daemon.errors import ConfigError, FrameError
    from niuts_daemon.volume.io import Volume, write_volume
    from niuts_daemon.volume.plusconfig import ReconParams, read_device_set
    from niuts_daemon.volume.reconstruct import frames_from_sequence, reconstruct

    if not args.out.lower().endswith((".mha", ".nrrd")):
        return _fail(f"--out {args.out}: must end in .mha or .nrrd")
    if bool(args.sequence) == bool(args.session):
        return _fail("give either --sequence SEQ.igs.mha --config DEVICESET.xml, or --session S.h5 --plane NAME")
    try:
        if args.sequence:
            from drivers.imaging.plus import read_sequence

            if not args.config:
                return _fail("--sequence needs --config PLUS_DEVICESET.xml (its VolumeReconstruction element)")
            ds = read_device_set(args.config)
            frames, params, fixed = frames_from_sequence(read_sequence(args.sequence)), ds.params, ds.transforms
        else:
            from niuts_daemon.volume.session import frames_from_session

            if not args.plane:
                return _fail("--session needs --plane NAME (which probe's frames to reconstruct)")
            frames, fixed = frames_from_session(args.session, args.plane), {}
            params = ReconParams(
                spacing=(args.spacing_mm,) * 3,
                interpolation=args.interpolation,
                compounding=args.compounding,
                fill_holes=args.fill_holes,
            )
        t0 = time.perf_counter()
        res = reconstruct(frames, params, fixed)
        dt = time.perf_counter() - t0
    except (ConfigError, FrameError, ValueError) as exc:
        return _fail(str(exc))
    g = res.grid
    write_volume(args.out, Volume(g.data, g.origin, g.spacing), compress=not args.no_compression)
    print(
        json.dumps(
            {
                "out": args.out,
                "size": list(g.shape_xyz),
                "origin_mm": [float(v) for v in g.origin],
                "spacing_mm": [float(v) for v in g.spacing],
                "frames_used": res.frames_used,
                "frames_total": res.frames_total,
                "filled_fraction": float((g.acc > 0).mean()),
                "seconds": round(dt, 3),
            }
        )
    )
    return 0


def _volume_compare(args: argparse.Namespace) -> int:
    import numpy as np

    from niuts_daemon.errors import FrameError
    from niuts_daemon.volume.io import read_volume

    try:
        a, b = read_volume(args.a), read_volume(args.b)
    except FrameError as exc:
        return _fail(str(exc))
    same_geom = (
        a.data.shape == b.data.shape
        and np.allclose(a.origin, b.origin, atol=args.tol_mm)
        and np.allclose(a.spacing, b.spacing, atol=1e-6)
    )
    out = {
        "size": [list(a.data.shape[::-1]), list(b.data.shape[::-1])],
        "origin_mm": [a.origin.tolist(), b.origin.tolist()],
        "spacing_mm": [a.spacing.tolist(), b.spacing.tolist()],
        "same_geometry": bool(same_geom),
    }
    if a.data.shape == b.data.shape:
        out["identical_fraction"] = float(np.mean(a.data == b.data))
        nz = (a.data > 0) | (b.data > 0)
        out["identical_fraction_in_scanned"] = float(np.mean(a.data[nz] == b.data[nz])) if nz.any() else 1.0
    print(json.dumps(out))
    return 0 if same_geom and out.get("identical_fraction", 0.0) >= args.min_identical else 1


def add_parser(sub) -> None:
    """Register ``volume``, ``segment`` and ``plan`` on the ``niuts`` subcommands."""
    vol = sub.add_parser("volume", help="3-D ultrasound volumes (PLUS-compatible reconstruction)")
    vsub = vol.add_subparsers(dest="volume_command", required=True, metavar="ACTION")
    b = vsub.add_parser("build", help="reconstruct a volume from a tracked sequence with a PLUS device set")
    b.add_argument("--sequence", metavar="SEQ.igs.mha", help="PLUS tracked sequence (.igs.mha/.nrrd)")
    b.add_argument("--config", metavar="PLUS_DEVICESET.xml", help="device set with VolumeReconstruction")
    b.add_argument("--session", metavar="S.h5", help="or: a session recording of a robot scan (niuts ctl record)")
    b.add_argument("--plane", metavar="NAME", help="with --session: the plane whose frames to use")
    b.add_argument("--spacing-mm", type=float, default=0.5, help="with --session: voxel size")
    b.add_argument("--interpolation", choices=("NEAREST_NEIGHBOR", "LINEAR"), default="LINEAR", help="with --session")
    b.add_argument("--compounding", choices=("LATEST", "MEAN", "MAXIMUM"), default="MEAN", help="with --session")
    b.add_argument("--fill-holes", action="store_true", help="with --session: fill empty voxels between frames")
    b.add_argument("--out", required=True, metavar="VOL.mha|VOL.nrrd")
    b.add_argument("--no-compression", action="store_true", help="write raw voxels")
    b.set_defaults(func=_volume_build)
    c = vsub.add_parser("compare", help="compare two volumes: geometry and identical voxels (exit 1 if they differ)")
    c.add_argument("a")
    c.add_argument("b")
    c.add_argument("--min-identical", type=float, default=0.99, help="fraction of identical voxels required")
    c.add_argument("--tol-mm", type=float, default=1e-3, help="origin tolerance (MetaImage headers round it)")
    c.set_defaults(func=_volume_compare)

    from niuts_daemon.planning import cli as planning_cli

    planning_cli.add_parsers(sub)
