"""``niuts calibrate probe | hand-eye | spacing | chain | verify | check | simulate``: the calibration toolchain from the command line.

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


def _hand_eye(args: argparse.Namespace) -> int:
    import numpy as np

    from niuts_daemon.calibration import handeye
    from niuts_daemon.calibration.phantom import CalibrationError

    truth = None
    registered = None
    inputs: dict = {}
    try:
        if args.poses:
            from niuts_daemon.calibration.fcal import sha256

            inputs["poses"] = {
                "path": str(args.poses),
                "sha256": sha256(args.poses) if Path(args.poses).exists() else "",
            }
            try:
                data = json.loads(Path(args.poses).read_text())
                b_e, t_p = np.asarray(data["ee_to_base"], float), np.asarray(data["marker_to_tracker"], float)
                registered = np.asarray(data["tracker_to_base"], float) if "tracker_to_base" in data else None
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise CalibrationError(
                    f"{args.poses}: expected JSON with ee_to_base and marker_to_tracker (lists of 4x4): {exc}"
                ) from None
        else:
            rng = np.random.default_rng(args.seed)
            truth = np.eye(4)
            truth[:3, :3] = handeye.rotation([1.0, 2.0, 3.0], 0.5)
            truth[:3, 3] = [20.0, -35.0, 80.0]
            tracker = np.eye(4)
            tracker[:3, :3] = handeye.rotation([0.0, 1.0, 0.2], 2.0)
            tracker[:3, 3] = [500.0, 100.0, -200.0]
            b_e, t_p = handeye.simulate(args.simulate, rng, truth, tracker, args.noise_mm, args.noise_deg)
            inputs["simulated"] = {
                "poses": args.simulate,
                "seed": args.seed,
                "noise_mm": args.noise_mm,
                "noise_deg": args.noise_deg,
            }
        if registered is not None:  # the tracker registered to the base: X per pose, no AX = XB needed
            results = {"registered": handeye.solve_registered(b_e, t_p, registered)}
        elif args.method == "all":
            results = handeye.solve_all(b_e, t_p)
        else:
            results = {}
            r = handeye.solve(b_e, t_p, "daniilidis" if args.method == "refined" else args.method)
            results[args.method] = handeye.refine(r, b_e, t_p) if args.method == "refined" else r
    except CalibrationError as exc:
        print(f"niuts: calibrate hand-eye: {exc}", file=sys.stderr)
        return 1
    report: dict = {"poses": len(b_e), "methods": {}}
    # the joint least-squares solution when all were run: it minimises what the tracker measures
    best = results.get("refined") or next(iter(results.values()))
    for name, r in results.items():
        s = r.summary()
        if truth is not None:
            s["error_deg"], s["error_mm"] = handeye.pose_error(r.marker_to_ee, truth)
        report["methods"][name] = s
        extra = f"  vs truth {s['error_deg']:.3f} deg {s['error_mm']:.3f} mm" if truth is not None else ""
        print(
            f"{name:>11}: residual {s['residual_mm']['mean']:.3f} mm {s['residual_deg']['mean']:.3f} deg (mean){extra}"
        )
    import datetime as dt

    report["marker_to_ee"] = best.marker_to_ee.tolist()
    report["method"] = best.method
    report["residuals"] = {"tracker_mm": float(best.residual_mm.mean()), "tracker_deg": float(best.residual_deg.mean())}
    report["date"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    report["inputs"] = inputs
    print(f"marker_to_ee (probe to end-effector) from {best.method}")
    _write_json(args.json, report)
    return 0


def _pair(text: str) -> tuple[float, float, float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--pair {text!r}: expected X1,Y1,X2,Y2,MM (numbers)") from None
    if len(v) != 5:
        raise argparse.ArgumentTypeError(f"--pair {text!r}: expected five numbers X1,Y1,X2,Y2,MM, got {len(v)}")
    return v


def _load_image(path: str, frame: int):
    import cv2

    from niuts_daemon.calibration.phantom import CalibrationError

    if path.endswith((".mha", ".nrrd")):
        from drivers.imaging.plus import read_sequence
        from niuts_daemon.errors import FrameError

        try:
            seq = read_sequence(path)
        except FrameError as exc:
            raise CalibrationError(str(exc)) from None
        if not 0 <= frame < len(seq):
            raise CalibrationError(f"{path}: --frame {frame}: the sequence has frames 0..{len(seq) - 1}")
        return seq.frames[frame]
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"{path}: cannot read as an image")
    return img


def _spacing(args: argparse.Namespace) -> int:
    from niuts_daemon.calibration import spacing
    from niuts_daemon.calibration.phantom import CalibrationError

    try:
        pairs = list(args.pair)
        if args.image:
            img = _load_image(args.image, args.frame)
            refined = []
            for x1, y1, x2, y2, d in pairs:
                a = spacing.refine_point(img, x1, y1, args.refine_px)
                b = spacing.refine_point(img, x2, y2, args.refine_px)
                refined.append((*a, *b, d))
            pairs = refined
        res = spacing.from_distances(pairs)
    except CalibrationError as exc:
        print(f"niuts: calibrate spacing: {exc}", file=sys.stderr)
        return 1
    rep = res.summary() | {"pairs": [list(p) for p in pairs]}
    _write_json(args.json, rep)
    kind = "per axis" if res.per_axis else "isotropic"
    print(
        f"spacing {res.x_mm:.5f} x {res.y_mm:.5f} mm/px ({kind}, {len(pairs)} measurement(s)); "
        f"largest residual {rep['max_residual_mm']:.3f} mm"
    )
    return 0


def _plane_file(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--probe {text!r}: expected PLANE=PROBE.json")
    return name, path


def _chain(args: argparse.Namespace) -> int:
    from niuts_daemon.calibration import chain

    try:
        data = chain.build(dict(args.probe), args.hand_eye)
        chain.validate(data, args.out)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"niuts: calibrate chain: cannot build from the reports: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    except chain.ChainError as exc:
        print(f"niuts: calibrate chain: {exc}", file=sys.stderr)
        return 1
    Path(args.out).write_text(json.dumps(data, indent=1) + "\n")
    print(
        f"{args.out}: chain with planes {sorted(data['planes'])} and probe_to_ee; sha256 {chain.file_sha256(args.out)}"
    )
    return 0


def _verify(args: argparse.Namespace) -> int:
    from niuts_daemon.calibration import chain

    limits = chain.ChainLimits()
    planes: list[str] = []
    if args.config:
        from niuts_daemon.config import load_config
        from niuts_daemon.errors import ConfigError

        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            print(f"niuts: {exc}", file=sys.stderr)
            return 2
        limits = limits_from_config(cfg)
        planes = [p.name for p in cfg.imaging.planes]
    guard = chain.ChainGuard(args.file, limits, planes)
    reasons = guard.refusals()
    if reasons:
        print(f"{args.file}: arming would be refused:", file=sys.stderr)
        for r in reasons:
            print(f"  - {r}", file=sys.stderr)
        return 1
    res = ", ".join(f"{k} {v:.3g}" for k, v in guard.chain.residuals().items()) if guard.chain else ""
    print(f"{args.file}: OK (sha256 {guard.sha256}); {res}")
    return 0


def limits_from_config(cfg):
    """The chain limits of a configuration's ``[calibration]`` section."""
    from niuts_daemon.calibration.chain import ChainLimits

    c = cfg.calibration
    return ChainLimits(c.max_age_days, c.max_validation_3d_mm, c.max_hand_eye_residual_mm, c.max_hand_eye_residual_deg)


def _check(args: argparse.Namespace) -> int:
    from niuts_daemon.calibration import chain, check
    from niuts_daemon.calibration.phantom import CalibrationError

    kin = None
    if args.config:
        from niuts_daemon.config import load_config
        from niuts_daemon.errors import ConfigError
        from niuts_daemon.robot import kinematics

        try:
            kin = kinematics.build(load_config(args.config).robot)
        except ConfigError as exc:
            print(f"niuts: {exc}", file=sys.stderr)
            return 2
    try:
        c = chain.load(args.chain)
        res = check.check_points(c, check.load_points(args.points, kin))
    except (chain.ChainError, CalibrationError) as exc:
        print(f"niuts: calibrate check: {exc}", file=sys.stderr)
        return 1
    rep = res.summary() | {"chain": {"path": str(args.chain), "sha256": c.sha256}}
    _write_json(args.json, rep)
    m, s = rep["mean_mm"], rep["std_mm"]
    print(f"{rep['points']} points   dx      dy      dz      dd  (mm, mapped - true, base axes)")
    print(f"mean        {m['dx']:7.3f} {m['dy']:7.3f} {m['dz']:7.3f} {m['dd']:7.3f}")
    print(
        f"std         {s['dx']:7.3f} {s['dy']:7.3f} {s['dz']:7.3f} {s['dd']:7.3f}   (largest dd {rep['max_dd_mm']:.3f})"
    )
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from niuts_daemon.calibration import synthetic
    from niuts_daemon.calibration.phantom import CalibrationError, read_phantom

    try:
        phantom = read_phantom(args.phantom)
    except CalibrationError as exc:
        print(f"niuts: calibrate simulate: {exc}", file=sys.stderr)
        return 1
    paths = synthetic.write_scan(
        args.out, phantom, synthetic.default_image_to_probe(), args.frames, args.validation_frames, args.seed
    )
    print(f"{args.out}: {paths['calibration']}, {paths['validation']}; the true ImageToProbe in {paths['truth']}")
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

    he = csub.add_parser("hand-eye", help="AX = XB: the probe's marker on the end-effector (OpenCV's five methods)")
    src = he.add_mutually_exclusive_group(required=True)
    src.add_argument("--poses", metavar="POSES.json", help="JSON: ee_to_base and marker_to_tracker, lists of 4x4")
    src.add_argument("--simulate", type=int, metavar="N", help="simulated robot + tracker data with a known answer")
    he.add_argument("--noise-mm", type=float, default=0.1, help="with --simulate: tracker noise per axis, mm (sd)")
    he.add_argument("--noise-deg", type=float, default=0.1, help="with --simulate: tracker rotation noise, deg (sd)")
    he.add_argument("--seed", type=int, default=0)
    he.add_argument(
        "--method", choices=("all", "refined", "tsai", "park", "horaud", "andreff", "daniilidis"), default="all"
    )
    he.add_argument("--json", metavar="OUT.json")
    he.set_defaults(func=_hand_eye)

    spc = csub.add_parser("spacing", help="pixel spacing (mm/px) from known distances between image points")
    spc.add_argument(
        "--pair",
        action="append",
        type=_pair,
        required=True,
        metavar="X1,Y1,X2,Y2,MM",
        help="two image points (px) and their true distance (mm); repeat in two directions for a scale per axis",
    )
    spc.add_argument(
        "--image", metavar="FILE", help="PNG/TIFF or PLUS sequence: refine each point to its echo's centroid"
    )
    spc.add_argument("--frame", type=int, default=0, help="frame of a sequence given as --image")
    spc.add_argument("--refine-px", type=int, default=8, help="search radius for the refinement, px")
    spc.add_argument("--json", metavar="OUT.json")
    spc.set_defaults(func=_spacing)

    ch = csub.add_parser("chain", help="the chain file (eq. 5) from probe and hand-eye reports")
    ch.add_argument(
        "--probe",
        action="append",
        type=_plane_file,
        required=True,
        metavar="PLANE=PROBE.json",
        help="a `niuts calibrate probe --json` report for each imaging plane",
    )
    ch.add_argument("--hand-eye", required=True, metavar="HE.json", help="a `niuts calibrate hand-eye --json` report")
    ch.add_argument("--out", required=True, metavar="CHAIN.json")
    ch.set_defaults(func=_chain)

    vf = csub.add_parser("verify", help="would the daemon arm with this chain file? (every reason it would not)")
    vf.add_argument("file", metavar="CHAIN.json")
    vf.add_argument("--config", metavar="FILE", help="the daemon's configuration: its planes and [calibration] limits")
    vf.set_defaults(func=_verify)

    ck = csub.add_parser("check", help="the whole chain against known points seen in the image (Tang Table 5)")
    ck.add_argument("--chain", required=True, metavar="CHAIN.json")
    ck.add_argument(
        "--points",
        required=True,
        metavar="POINTS.json",
        help="observations: plane, pixel [u, v], truth_mm [x, y, z] in the base, ee_to_base (4x4) or joints",
    )
    ck.add_argument("--config", metavar="FILE", help="the robot's kinematics, for observations given as joints")
    ck.add_argument("--json", metavar="OUT.json")
    ck.set_defaults(func=_check)

    sm = csub.add_parser("simulate", help="a synthetic tracked N-wire scan (PLUS files) with a known ImageToProbe")
    sm.add_argument("--phantom", required=True, metavar="DEVICESET.xml")
    sm.add_argument("--out", required=True, metavar="DIR")
    sm.add_argument("--frames", type=int, default=40, help="calibration frames")
    sm.add_argument("--validation-frames", type=int, default=20)
    sm.add_argument("--seed", type=int, default=0)
    sm.set_defaults(func=_simulate)
