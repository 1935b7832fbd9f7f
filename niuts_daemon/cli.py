"""The ``niuts`` command line.

niuts run [--config FILE] [--duration S]     run the controller in the foreground
niuts config check [FILE]                    validate a configuration file and exit
niuts safe-off [--config FILE]               write level 0 / enable off to the HIFU output unit
niuts guard --pid PID ...                    the guard process (spawned by the service)
niuts robot ik|fk|workspace ...              the kinematic models
niuts volume build --sequence S --config X --out V   3-D reconstruction (PLUS device set)
niuts segment / niuts plan make|evaluate     Livewire segmentation, spot plans, evaluation
niuts sim record --seconds S --out DIR       render a simulated sequence with ground truth
niuts template build --video V --roi X,Y,W,H --out T.npz   build a (robust) template
niuts track --video V --template T.npz --out TRAJ.csv       track a recording offline
niuts calibrate probe|hand-eye|spacing|chain|verify|check    the calibration toolchain
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from niuts_daemon.config import DEFAULT_CONFIG_PATH, load_config, load_or_report
from niuts_daemon.errors import ConfigError


def _run(args: argparse.Namespace) -> int:
    """``niuts run``: the controller in the foreground until a signal or ``--duration``."""
    from niuts_daemon import logs
    from niuts_daemon.service import Service

    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    logs.configure(cfg.log.format, cfg.log.level)
    if args.duration is not None and args.duration <= 0:
        print("niuts: --duration must be positive", file=sys.stderr)
        return 2

    async def main() -> int:
        from niuts_daemon.tracking.template import TemplateError

        try:
            svc = Service(cfg, control=not args.no_control)
        except TemplateError as exc:
            print(f"niuts: {exc}", file=sys.stderr)
            return 1
        return await svc.run(duration=args.duration, handle_signals=True)

    try:
        import uvloop  # optional: lower timer lateness (0.6-0.8 ms p99 vs 1.1 ms)

        return uvloop.run(main())
    except ImportError:
        return asyncio.run(main())


def _output_section(path: str | None):
    """Only the ``[hifu.output]`` section of the configuration, validated alone: the last off
    path must not depend on the rest of the file being valid. Raises ConfigError."""
    import tomllib

    from pydantic import BaseModel, ValidationError

    from niuts_daemon.config import ModbusPowerBackend, SimPowerBackend

    p = path or str(DEFAULT_CONFIG_PATH)
    try:
        with open(p, "rb") as f:
            d = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(p, [str(exc)]) from None
    section = d.get("hifu", {}).get("output") if isinstance(d.get("hifu"), dict) else None
    if not isinstance(section, dict):
        raise ConfigError(p, ["no [hifu.output] section"])
    models: dict[str, type[BaseModel]] = {"modbus": ModbusPowerBackend, "sim": SimPowerBackend}
    backend = section.get("backend")
    model = models.get(backend) if isinstance(backend, str) else None
    if model is None:
        raise ConfigError(p, [f"[hifu.output]: backend {backend!r}: expected 'modbus' or 'sim'"])
    try:
        return model.model_validate(section)
    except ValidationError as exc:
        raise ConfigError(p, [f"[hifu.output]: {exc}"]) from None


def _safe_off(args: argparse.Namespace) -> int:
    """Write the safe state (level 0, enable off) to the HIFU output unit straight from the
    configuration's ``[hifu.output]`` section alone (the rest may be broken), without the
    daemon: the service unit's ExecStopPost, so that power is off however the daemon ended
    (crash, SIGKILL, OOM)."""
    try:
        out = _output_section(args.config)
    except ConfigError as exc:
        print(f"niuts: {exc}", file=sys.stderr)
        return 2
    if out.backend != "modbus":
        print(f"niuts: safe-off: the {out.backend} output goes off with the simulated room; nothing to write")
        return 0

    async def main() -> int:
        from drivers.power.modbus import ModbusPowerOutput
        from niuts_daemon.errors import DeviceError

        dev = ModbusPowerOutput(out, name="power:safe-off")
        try:
            await dev.connect()  # connect writes level 0 / enable off and reads it back
        except DeviceError as exc:
            print(
                f"niuts: safe-off FAILED: {exc}; the module's host watchdog is the remaining off path", file=sys.stderr
            )
            return 1
        finally:
            if dev.client is not None:
                dev.client.close()
        print(f"niuts: safe-off: {out.host}:{out.port} level 0, enable off (read back)")
        return 0

    return asyncio.run(main())


def _config_check(args: argparse.Namespace) -> int:
    path = args.file
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    planes = ", ".join(f"{p.name} ({p.source.backend})" for p in cfg.imaging.planes)
    print(
        f"{path or DEFAULT_CONFIG_PATH}: OK: {len(cfg.imaging.planes)} plane(s): {planes}; "
        f"robot {cfg.robot.model}; target {cfg.target.kind} (limit {cfg.target.limit_mm} mm)"
    )
    return 0


def _sim_record(args: argparse.Namespace) -> int:
    from pathlib import Path

    from simroom.clips import record

    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    if args.seconds <= 0:
        print("niuts: --seconds must be positive", file=sys.stderr)
        return 2

    def progress(k: int, n: int) -> None:
        if sys.stderr.isatty() and (k % 10 == 0 or k == n):
            print(f"\rrendering frame {k}/{n}", end="" if k < n else "\n", file=sys.stderr, flush=True)

    meta = record(
        cfg, args.seconds, Path(args.out), fps=args.fps, follow=args.follow, lag_s=args.lag, progress=progress
    )
    r = meta["render_ms_per_frame"]
    print(
        f"{args.out}: {meta['frames']} frames x {len(meta['planes'])} planes at {meta['fps']:g} fps; "
        f"render {r['median']:.1f} ms/frame median; ROI {meta['suggested_roi_px']}"
    )
    return 0


def _roi(text: str) -> tuple[int, int, int, int]:
    try:
        v = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"ROI {text!r}: expected X,Y,W,H in pixels") from None
    if len(v) != 4 or min(v) < 0:
        raise argparse.ArgumentTypeError(f"ROI {text!r}: expected four non-negative integers X,Y,W,H")
    return v


def _template_build(args: argparse.Namespace) -> int:
    from niuts_daemon.errors import FrameError
    from niuts_daemon.recordings import read_all
    from niuts_daemon.tracking import offline, template

    try:
        t = offline.build_template(*read_all(args.video, fps=args.fps), args.roi, args.method)
    except (template.TemplateError, FrameError) as exc:
        print(f"niuts: {exc}", file=sys.stderr)
        return 1
    template.save(t, args.out)
    print(offline.summary(t, args.out), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        offline.write_diagnostics(args.json, t, args.out)
    return 0


def _track(args: argparse.Namespace) -> int:
    from niuts_daemon.errors import FrameError
    from niuts_daemon.recordings import read_all
    from niuts_daemon.tracking import offline, template

    try:
        t = template.load(args.template)
        frames, ts = read_all(args.video, fps=args.fps)
    except (template.TemplateError, FrameError) as exc:
        print(f"niuts: {exc}", file=sys.stderr)
        return 1
    outs = offline.track_frames(offline.tracker_for(t), frames, ts)
    offline.write_csv(args.out, ts, outs)
    if args.plot:
        offline.plot(args.plot, ts, outs, f"{args.video} ({t.method} template)")
    n = sum(o.state == "tracking" for o in outs)
    print(f"{args.out}: {len(outs)} frames, tracking in {n} ({100 * n / max(1, len(outs)):.1f} %)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``niuts`` argument parser with every subcommand."""
    ap = argparse.ArgumentParser(prog="niuts", description="NIUTS HIFU tracking controller")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run the controller in the foreground")
    run.add_argument("--config", metavar="FILE", help="configuration file (default: the built-in simulator config)")
    run.add_argument("--duration", type=float, metavar="S", help="stop cleanly after S seconds")
    run.add_argument("--no-control", action="store_true", help="no control socket (niuts ctl cannot reach this run)")
    run.set_defaults(func=_run)

    from niuts_daemon.operator import client as ctl
    from niuts_daemon.records import export, report

    ctl.build_parser(sub)
    report.add_parser(sub)
    export.add_parser(sub)

    from niuts_daemon import guard

    guard.build_parser(sub)

    so = sub.add_parser("safe-off", help="write the safe state to the HIFU output unit (systemd ExecStopPost)")
    so.add_argument("--config", metavar="FILE")
    so.set_defaults(func=_safe_off)

    cfg = sub.add_parser("config", help="configuration tools")
    csub = cfg.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    chk = csub.add_parser("check", help="validate a configuration file without running")
    chk.add_argument("file", nargs="?", help="file to check (default: the built-in config)")
    chk.set_defaults(func=_config_check)
    tp = sub.add_parser("template", help="templates for tracking")
    tsub = tp.add_subparsers(dest="template_command", required=True, metavar="ACTION")
    tb = tsub.add_parser("build", help="build a (robust) template from a pre-operative recording")
    tb.add_argument("--video", required=True, metavar="PREOP", help="video file, frame folder or PLUS sequence")
    tb.add_argument("--roi", required=True, type=_roi, metavar="X,Y,W,H", help="template in pixels of the first frame")
    tb.add_argument("--method", choices=("robust", "plain"), default="robust")
    tb.add_argument("--out", required=True, metavar="T.npz")
    tb.add_argument("--fps", type=float, default=30.0, help="frame rate of a PNG/TIFF folder (it has no timestamps)")
    tb.add_argument("--json", metavar="FILE", help="write the build's diagnostics as JSON ('-' for stdout)")
    tb.set_defaults(func=_template_build)

    tr = sub.add_parser("track", help="track a template through a recording into a CSV")
    tr.add_argument("--video", required=True, metavar="LIVE")
    tr.add_argument("--template", required=True, metavar="T.npz")
    tr.add_argument("--out", required=True, metavar="TRAJ.csv")
    tr.add_argument("--plot", metavar="OUT.png", help="also plot trajectory and correlation over time")
    tr.add_argument("--fps", type=float, default=30.0, help="frame rate of a PNG/TIFF folder (it has no timestamps)")
    tr.set_defaults(func=_track)

    from niuts_daemon.robot import cli as robot_cli

    robot_cli.add_parser(sub)

    from niuts_daemon.volume import cli as volume_cli  # volume, segment, plan: handlers import lazily

    volume_cli.add_parser(sub)
    from niuts_daemon.calibration import cli as calibrate_cli

    calibrate_cli.add_parser(sub)

    sim = sub.add_parser("sim", help="the simulated patient and treatment room")
    ssub = sim.add_subparsers(dest="sim_command", required=True, metavar="ACTION")
    rec = ssub.add_parser("record", help="render a sequence (lossless video per plane + ground truth)")
    rec.add_argument("--seconds", type=float, required=True, metavar="S")
    rec.add_argument("--out", required=True, metavar="DIR")
    rec.add_argument("--fps", type=float, default=None, help="frame rate (default: service.frame_rate_hz)")
    rec.add_argument(
        "--follow",
        choices=("none", "truth"),
        default="none",
        help="keep the probes still, or move them with the target (lagging by --lag)",
    )
    rec.add_argument("--lag", type=float, default=0.1, metavar="S")
    rec.add_argument("--config", metavar="FILE")
    rec.set_defaults(func=_sim_record)
    room = ssub.add_parser(
        "room", help="the simulated treatment room as its own process, every device on its real transport"
    )
    room.add_argument(
        "--config", metavar="FILE", help="room configuration (patient, probes, robot); default the built-in one"
    )
    room.add_argument("--dir", default="niuts-room", help="where daemon.toml, room.json, truth.jsonl and the logs go")
    room.add_argument("--faults", metavar="FILE", help="timed faults: a JSON list of {at_s, fault, arg}")
    room.set_defaults(func=_sim_room)
    nw = ssub.add_parser(
        "nwire-scan",
        help="the room's calibration session: tracked N-wire scans per plane and hand-eye poses (PLUS files)",
    )
    nw.add_argument("--config", metavar="FILE", help="room configuration (its [sim.chain_error] is the true chain)")
    nw.add_argument("--out", required=True, metavar="DIR", help="where the scans, phantoms and hand-eye poses go")
    nw.add_argument("--frames", type=int, default=40, help="calibration frames per plane")
    nw.add_argument("--validation-frames", type=int, default=20, help="validation frames per plane")
    nw.add_argument("--hand-eye-poses", type=int, default=20)
    nw.add_argument("--noise-mm", type=float, default=0.05, help="tracker noise per axis, mm (sd)")
    nw.add_argument("--noise-deg", type=float, default=0.05, help="tracker rotation noise, deg (sd)")
    nw.add_argument("--seed", type=int, default=0)
    nw.set_defaults(func=_sim_nwire_scan)
    return ap


def _sim_nwire_scan(args: argparse.Namespace) -> int:
    from simroom.nwire import NWireScan, ScanSettings

    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    counts = {"--frames": args.frames, "--validation-frames": args.validation_frames}
    counts["--hand-eye-poses"] = args.hand_eye_poses
    for flag, n in counts.items():
        if n < 3:
            print(f"niuts: sim nwire-scan: {flag} {n}: at least 3 are needed", file=sys.stderr)
            return 2
    if args.noise_mm < 0 or args.noise_deg < 0:
        print("niuts: sim nwire-scan: --noise-mm and --noise-deg must not be negative", file=sys.stderr)
        return 2
    settings = ScanSettings(
        args.frames, args.validation_frames, args.hand_eye_poses, args.noise_mm, args.noise_deg, args.seed
    )
    try:
        paths = NWireScan(cfg, settings).write(args.out)
    except ValueError as exc:
        print(f"niuts: sim nwire-scan: {exc}", file=sys.stderr)
        return 1
    out = args.out
    planes = [p.name for p in cfg.imaging.planes]
    print(f"{out}: N-wire scans of planes {planes}, hand-eye poses, the room's true chain in {paths['truth']}")
    print("calibrate with:")
    for p in planes:
        print(
            f"  niuts calibrate probe --calibration {out}/{p}-calibration.igs.mha "
            f"--validation {out}/{p}-validation.igs.mha --phantom {out}/phantom-{p}.xml --json {out}/probe-{p}.json"
        )
    print(f"  niuts calibrate hand-eye --poses {out}/hand-eye.json --json {out}/hand-eye-report.json")
    probes = " ".join(f"--probe {p}={out}/probe-{p}.json" for p in planes)
    print(f"  niuts calibrate chain {probes} --hand-eye {out}/hand-eye-report.json --out {out}/chain.json")
    return 0


def _sim_room(args: argparse.Namespace) -> int:
    from simroom.hwroom import run_args

    return run_args(args)


def main(argv: list[str] | None = None) -> int:
    """Run the ``niuts`` command line; returns the exit status."""
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
