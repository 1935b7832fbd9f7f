"""``niuts segment`` and ``niuts plan make|evaluate`` (registered by :mod:`niuts_daemon.volume.cli`).

niuts segment --volume VOL.nrrd --anchors ANCHORS.json --out SEG.json [--labels LABELS.nrrd]
niuts plan make --segmentation SEG.json --out PLAN.toml [--margin-mm M] [--spacing-mm S] ...
niuts plan simulate --plan PLAN.toml --out TRUTH.json [--noise-mm 0.2] [--dropout START,LEN]
niuts plan evaluate --segmentation SEG.json --plan PLAN.toml [--delivered D.json] [--figure F.png]

Anchors: ``{"slices": [{"anchors_mm": [[x, y, z], ...]}, ...]}`` (base frame, mm; at least 3
points per slice, all on one slice of the volume). Bad input exits 2 naming what was wrong.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path


def _fail(msg: str) -> int:
    print(f"niuts: {msg}", file=sys.stderr)
    return 2


def _segment(args: argparse.Namespace) -> int:
    from niuts_daemon.errors import FrameError
    from niuts_daemon.planning.livewire import LivewireParams
    from niuts_daemon.planning.segmentation import SegmentationError, anchors_to_slices, segment, write_segmentation
    from niuts_daemon.volume.io import Volume, read_volume, write_volume

    try:
        vol = read_volume(args.volume)
        doc = json.loads(Path(args.anchors).read_text())
        if not isinstance(doc, dict) or not isinstance(doc.get("slices"), list):
            raise SegmentationError(f"{args.anchors}: expected {{'slices': [{{'anchors_mm': [[x, y, z], ...]}}]}}")
        groups = [s.get("anchors_mm") or [] for s in doc["slices"] if isinstance(s, dict)]
        anchored = anchors_to_slices(vol, groups)
        if args.smooth_slices < 0:
            raise SegmentationError(f"--smooth-slices must be 0 or more, got {args.smooth_slices}")
        p = LivewireParams(smooth_px=args.smooth_px, smooth_slices=args.smooth_slices)
        if args.smooth_slices == 0:
            p = replace(p, smooth_rays=0.0)
        seg = segment(vol, anchored, p, propagate_slices=not args.no_propagate)
    except (OSError, json.JSONDecodeError) as exc:
        return _fail(f"{args.anchors}: {exc}")
    except (FrameError, SegmentationError, ValueError) as exc:
        return _fail(str(exc))
    write_segmentation(args.out, seg, volume_name=str(Path(args.volume).resolve()))
    if args.labels:
        write_volume(args.labels, Volume(seg.labels(), vol.origin, vol.spacing, vol.direction))
    print(json.dumps({"out": args.out, "slices": sorted(seg.contours), "anchored": sorted(anchored)}))
    return 0


def _plan_make(args: argparse.Namespace) -> int:
    from niuts_daemon.errors import Unreachable
    from niuts_daemon.planning.plan import PlanError, PlanParams, make_plan, write_plan
    from niuts_daemon.planning.segmentation import SegmentationError, read_contours

    try:
        contours = read_contours(args.segmentation)
        params = PlanParams(
            ablation_diameter_mm=args.ablation_mm,
            spacing_mm=args.spacing_mm,
            margin_mm=args.margin_mm,
            planes_z_mm=tuple(args.plane_z) if args.plane_z else None,
            plane_spacing_mm=args.plane_spacing_mm,
            theta_deg=args.theta,
            phi_deg=args.phi,
            level=args.level,
            duration_s=args.duration_s,
            cooling_s=args.cooling_s,
            fill_gaps=not args.grid_only,
        )
        plan = make_plan(contours, params, name=args.name)
        volume = args.volume
        if volume is None:  # the scan the segmentation was drawn on
            volume = json.loads(Path(args.segmentation).read_text()).get("volume") or ""
        if volume:
            if not Path(volume).is_file():
                raise PlanError(
                    f"the planning scan {volume!r} is not a file (give --volume VOL, or --volume '' for none)"
                )
            volume = str(Path(volume).resolve())
        plan = replace(plan, volume=volume)
    except (SegmentationError, PlanError, Unreachable, ValueError) as exc:
        return _fail(str(exc))
    write_plan(args.out, plan)
    print(
        json.dumps(
            {"out": args.out, "spots": len(plan.spots), "planes_z_mm": list(plan.planes_z_mm), "volume": plan.volume}
        )
    )
    return 0


def _plan_evaluate(args: argparse.Namespace) -> int:
    from niuts_daemon.planning.evaluate import delivered_from_file, evaluate, figure
    from niuts_daemon.planning.plan import PlanError, read_plan
    from niuts_daemon.planning.segmentation import SegmentationError, read_contours

    try:
        contours = read_contours(args.segmentation)
        plan = read_plan(args.plan)
        delivered = delivered_from_file(args.delivered, plan) if args.delivered else None
        result = evaluate(plan, contours, delivered)
    except (SegmentationError, PlanError, ValueError) as exc:
        return _fail(str(exc))
    doc = result.to_json()
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1))
    if args.figure:
        figure(result, args.figure)
    print(json.dumps(doc))
    return 0


def _dropout(text: str) -> tuple[float, float]:
    try:
        a, d = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected START_S,LENGTH_S") from None
    return a, d


def _plan_simulate(args: argparse.Namespace) -> int:
    from niuts_daemon.planning.plan import PlanError, read_plan
    from niuts_daemon.planning.simulate import simulate

    try:
        plan = read_plan(args.plan)
    except PlanError as exc:
        return _fail(str(exc))
    res = simulate(plan, noise_mm=args.noise_mm, dropouts=tuple(args.dropout or ()), seed=args.seed)
    Path(args.out).write_text(json.dumps(res.truth, indent=1))
    if args.record:
        res.executor.write_delivered(args.record)
    print(
        json.dumps(
            {
                "out": args.out,
                "phase": res.executor.phase.value,
                "reason": res.executor.reason,
                "duration_s": round(res.duration_s, 3),
                "power_on_s": round(res.power_on_s, 3),
            }
        )
    )
    return 0 if res.executor.phase.value == "done" else 1


def add_parsers(sub) -> None:
    """Register ``segment`` and ``plan`` on the ``niuts`` subcommands."""
    sg = sub.add_parser("segment", help="Livewire segmentation of a lesion from anchor points, propagated over slices")
    sg.add_argument("--volume", required=True, metavar="VOL.nrrd|VOL.mha")
    sg.add_argument("--anchors", required=True, metavar="ANCHORS.json")
    sg.add_argument("--out", required=True, metavar="SEG.json", help="contours in base coordinates")
    sg.add_argument("--labels", metavar="LABELS.nrrd", help="also write the label volume (1 = lesion)")
    sg.add_argument("--no-propagate", action="store_true", help="only the anchored slices")
    sg.add_argument("--smooth-px", type=float, default=1.0, help="Gaussian smoothing against speckle (pixels)")
    sg.add_argument(
        "--smooth-slices",
        type=float,
        default=1.0,
        help="the propagated contours regularised over this many slices (Gaussian sigma; 0: each slice on its own)",
    )
    sg.set_defaults(func=_segment)

    pl = sub.add_parser("plan", help="treatment plans in base coordinates for the 5-DOF robot, and their evaluation")
    psub = pl.add_subparsers(dest="plan_command", required=True, metavar="ACTION")
    mk = psub.add_parser("make", help="fill the treatment plane(s) with spots; check each 5-DOF pose")
    mk.add_argument("--segmentation", required=True, metavar="SEG.json")
    mk.add_argument("--out", required=True, metavar="PLAN.toml")
    mk.add_argument("--name", default="breast-1")
    mk.add_argument("--ablation-mm", type=float, default=5.0, help="ablation diameter of one spot (Tang: 5.0)")
    mk.add_argument("--spacing-mm", type=float, default=3.5, help="spot grid spacing (Tang: 3.5)")
    mk.add_argument("--margin-mm", type=float, default=1.0, help="safety margin added around the lesion contour")
    mk.add_argument("--plane-z", type=float, action="append", metavar="Z_MM", help="a treatment plane (repeatable)")
    mk.add_argument("--plane-spacing-mm", type=float, default=10.0, help="between automatic planes (focal length)")
    mk.add_argument("--theta", type=float, default=90.0, help="beam angle in the mechanism plane (deg; 90 = up)")
    mk.add_argument("--phi", type=float, default=0.0, help="J1 rotation about the base z axis (deg)")
    mk.add_argument("--level", type=float, default=0.5, help="HIFU level, fraction of full scale")
    mk.add_argument("--duration-s", type=float, default=3.0, help="irradiation per spot")
    mk.add_argument("--cooling-s", type=float, default=6.0, help="cooling after each spot")
    mk.add_argument("--grid-only", action="store_true", help="Tang's plain grid: no extra spots in uncovered gaps")
    mk.add_argument(
        "--volume",
        metavar="VOL",
        help="the planning scan, which the daemon checks each spot's live image against "
        "(default: the segmentation's volume; '' for none)",
    )
    mk.set_defaults(func=_plan_make)
    sm = psub.add_parser("simulate", help="execute a plan on a simulated 5-DOF robot; write where power truly went")
    sm.add_argument("--plan", required=True, metavar="PLAN.toml")
    sm.add_argument("--out", required=True, metavar="TRUTH.json", help="delivered spots at their true positions")
    sm.add_argument("--record", metavar="EXEC.json", help="also the executor's own record (measured positions)")
    sm.add_argument("--noise-mm", type=float, default=0.2, help="measurement noise of the focus (SD, mm)")
    sm.add_argument("--dropout", type=_dropout, action="append", metavar="START_S,LENGTH_S", help="monitoring lost")
    sm.add_argument("--seed", type=int, default=0)
    sm.set_defaults(func=_plan_simulate)
    ev = psub.add_parser("evaluate", help="FNR (eq. 8), centroid deviation, overshoot, completion (Table 6)")
    ev.add_argument("--segmentation", required=True, metavar="SEG.json")
    ev.add_argument("--plan", required=True, metavar="PLAN.toml")
    ev.add_argument("--delivered", metavar="DELIVERED.json", help="delivered spots (default: every spot as planned)")
    ev.add_argument("--json", metavar="OUT.json", help="also write the figures as JSON")
    ev.add_argument("--figure", metavar="OUT.png", help="a figure like Tang's Fig. 12")
    ev.set_defaults(func=_plan_evaluate)
