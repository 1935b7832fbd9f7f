"""``niuts robot ik | fk | workspace``: the kinematic models from the command line.

Angles in degrees, lengths in mm; values printed as JSON with full float precision (repr), so
a script can feed ``ik``'s output to ``fk`` and get its input back. An unreachable pose or
out-of-range joint exits 2 with the reason on stderr.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from niuts_daemon.errors import Unreachable


def _model(args):
    from niuts_daemon.config import load_config
    from niuts_daemon.robot import kinematics

    if args.config:
        robot = load_config(args.config).robot
        if args.model and args.model != robot.model:
            raise SystemExit(f"niuts: --model {args.model} but {args.config} has robot.model = {robot.model}")
    else:
        robot = kinematics.DEFAULT_ROBOTS[args.model or "five_dof_parallel"]()
    return kinematics.build(robot), robot


def _ik(args) -> int:
    kin, robot = _model(args)
    try:
        if robot.model == "five_dof_parallel":
            if len(args.values) != 5:
                raise Unreachable("five_dof_parallel: ik takes THETA X Y Z PHI")
            q = kin.inverse(args.values)
        else:
            if len(args.values) != 3:
                raise Unreachable(f"{robot.model}: ik takes X Y Z (the focus)")
            q = kin.solve_focus(np.asarray(args.values), np.asarray(robot.home))
    except Unreachable as exc:
        print(f"niuts: unreachable: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({n: float(v) for n, v in zip(kin.joint_names, q, strict=True)}))
    return 0


def _fk(args) -> int:
    kin, robot = _model(args)
    try:
        if len(args.values) != len(kin.joint_names):
            raise Unreachable(f"{robot.model}: fk takes {' '.join(kin.joint_names)}")
        q = np.asarray(args.values, dtype=float)
        kin.check(q)
        if robot.model == "five_dof_parallel":
            out = dict(zip(("theta", "x", "y", "z", "phi"), kin.pose(q), strict=True))
        else:
            focus = kin.forward(q) @ np.append(robot.focus_in_ee_mm, 1.0)
            out = dict(zip("xyz", focus[:3], strict=True))
    except Unreachable as exc:
        print(f"niuts: unreachable: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: float(v) for k, v in out.items()}))
    return 0


def workspace_grid(kin, theta: float, phi: float, y: float, step: float, extent=(-300.0, 300.0, 0.0, 450.0)):
    """Reachable focus positions (x, z) on a grid for the beam angle theta: (xs, zs, ok)."""
    xs = np.arange(extent[0], extent[1] + step / 2, step)
    zs = np.arange(extent[2], extent[3] + step / 2, step)
    ok = np.zeros((len(zs), len(xs)), bool)
    for i, z in enumerate(zs):
        for j, x in enumerate(xs):
            try:
                kin.inverse((theta, x, y, z, phi))
                ok[i, j] = True
            except Unreachable:
                pass
    return xs, zs, ok


def _workspace(args) -> int:
    kin, robot = _model(args)
    if robot.model != "five_dof_parallel":
        print("niuts: workspace plots the five_dof_parallel model", file=sys.stderr)
        return 2
    xs, zs, ok = workspace_grid(kin, args.theta, args.phi, args.y, args.step)
    if not ok.any():
        print(f"niuts: no reachable focus position for theta = {args.theta} deg", file=sys.stderr)
        return 2
    zi, xi = np.nonzero(ok)
    print(
        json.dumps(
            {
                "theta": args.theta,
                "reachable_cells": int(ok.sum()),
                "step_mm": args.step,
                "x_mm": [float(xs[xi].min()), float(xs[xi].max())],
                "z_mm": [float(zs[zi].min()), float(zs[zi].max())],
            }
        )
    )
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 5))
        ax.imshow(ok, origin="lower", extent=(xs[0], xs[-1], zs[0], zs[-1]), cmap="Greens", alpha=0.8, aspect="equal")
        ax.set_xlabel("focus x (mm, mechanism frame)")
        ax.set_ylabel("focus z (mm above the slider rail)")
        ax.set_title(f"5-DOF robot: reachable focus positions, beam theta = {args.theta:g} deg (Table 2 ranges)")
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)
        print(f"{args.out}: written", file=sys.stderr)
    return 0


def add_parser(sub) -> None:
    """Add ``niuts robot`` (ik, fk, workspace) to the CLI's subcommand parsers ``sub``."""
    rp = sub.add_parser("robot", help="kinematics: inverse, forward, workspace")
    rsub = rp.add_subparsers(dest="robot_command", required=True, metavar="ACTION")

    def common(p):
        p.add_argument(
            "--model", choices=("five_dof_parallel", "xyz_stage"), help="built-in robot (default five_dof_parallel)"
        )
        p.add_argument("--config", metavar="FILE", help="use this configuration's robot instead")

    ik = rsub.add_parser("ik", help="joints for a pose: THETA X Y Z PHI (5-DOF) or X Y Z (stage)")
    ik.add_argument("values", nargs="+", type=float, metavar="V")
    common(ik)
    ik.set_defaults(func=_ik)
    fk = rsub.add_parser("fk", help="pose for joints: J1 J2 J3 J4 J5 (5-DOF) or X Y Z (stage)")
    fk.add_argument("values", nargs="+", type=float, metavar="J")
    common(fk)
    fk.set_defaults(func=_fk)
    ws = rsub.add_parser("workspace", help="reachable focus positions for one beam angle (PNG with --out)")
    ws.add_argument("--theta", type=float, default=90.0, help="beam angle, deg (90 = upright)")
    ws.add_argument("--phi", type=float, default=0.0)
    ws.add_argument("--y", type=float, default=0.0)
    ws.add_argument("--step", type=float, default=5.0, help="grid step, mm")
    ws.add_argument("--out", metavar="PNG")
    common(ws)
    ws.set_defaults(func=_workspace)
