"""``niuts calibrate probe | hand-eye | spacing | chain | verify``: the calibration toolchain from the command line.

Each prints a short summary and, with ``--json FILE``, writes its full report. Exit status: 0
done, 1 the calibration failed or the file was refused (the reason is printed), 2 bad usage.
Everything heavy is imported inside the command, so ``niuts --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _write_json(path: str | None, report: dict) -> None:
    if path:
        Path(path).write_text(json.dumps(report, indent=1) + "\n")


def _probe(args: argparse.Namespace) -> int:
    from niuts_daemon.calibration.fcal import calibrate_probe
    from niuts_daemon.calibration.phantom import CalibrationError

    try:
        result = calibrate_probe(args.calibration, args.validation, args.phantom)
    except CalibrationError as exc:
        print(f"niuts: calibrate probe: {exc}", file=sys.stderr)
        return 1
    rep = result.report()
    _write_json(args.json, rep)
    m = rep["image_to_probe"]
    rows = "\n".join("  " + "  ".join(f"{v: .6g}" for v in row) for row in m)
    v, c = rep["validation_3d_mm"], rep["calibration_3d_mm"]
    sx, sy = rep["pixel_size_mm"]
    print(
        f"ImageToProbe (px -> mm, MF image):\n{rows}\n"
        f"pixel size {sx:.5f} x {sy:.5f} mm; frames used {rep['frames_used']} of {rep['frames_with_pose']['calibration']} "
        f"(validation {rep['validation_frames_used']} of {rep['frames_with_pose']['validation']})\n"
        f"3-D error: validation {v['mean']:.3f} +- {v['std']:.3f} mm, calibration {c['mean']:.3f} +- {c['std']:.3f} mm "
        f"(best 95 %); dot to wire (validation) {rep['validation_wire_3d_mm']['mean']:.3f} mm"
    )
    return 0


def add_parser(sub) -> None:
    """Register ``niuts calibrate ...`` on the top-level subparsers."""
    cp = sub.add_parser("calibrate", help="calibration: probe (N-wire), hand-eye, pixel spacing, the chain file")
    csub = cp.add_subparsers(dest="calibrate_command", required=True, metavar="ACTION")
    pr = csub.add_parser("probe", help="N-wire probe calibration (ImageToProbe) from tracked PLUS sequences")
    pr.add_argument("--calibration", required=True, metavar="CAL.igs.mha", help="tracked calibration sequence")
    pr.add_argument("--validation", required=True, metavar="VAL.igs.mha", help="separate tracked validation sequence")
    pr.add_argument("--phantom", required=True, metavar="DEVICESET.xml", help="PLUS device set with PhantomDefinition")
    pr.add_argument("--json", metavar="OUT.json", help="write the full report here")
    pr.set_defaults(func=_probe)
