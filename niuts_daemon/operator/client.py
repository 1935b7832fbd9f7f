"""``niuts ctl``: the operator's client for the control socket.

    niuts ctl status                 the state, readable (--json: the reply as JSON)
    niuts ctl watch                  a live view: mode, correlation per plane, servo error, power, timing
    niuts ctl template [--seconds 30] [--roi X,Y,W,H ...]   record the pre-operative clip, build the template
    niuts ctl track on|off           niuts ctl follow on|off
    niuts ctl plan FILE              load a treatment plan (JSON or TOML: name, [[spots]] offset_mm, level, dwell_s;
                                     or an absolute plan from niuts plan make: format = "niuts-absolute-plan")
    niuts ctl plan-record [--out F]  the absolute plan's delivered spots, as niuts plan evaluate --delivered reads them
    niuts ctl arm                    niuts ctl fire        niuts ctl stop        niuts ctl ack
    niuts ctl record on|off          niuts ctl shutdown
    niuts ctl home [--speed S]       the robot to its configured home (DISARMED, following off)
    niuts ctl jog AXIS DIST [--speed S]        a joint (J1.., X..) or the focus along x|y|z by DIST mm/deg
    niuts ctl move V V V [V V] [--speed S]     to a pose: THETA X Y Z PHI (5-DOF), the focus X Y Z (xyz stage)
    niuts ctl rotate DEG [--about phi|theta]   the beam about the fixed focus (5-DOF)
    niuts ctl scan x|y|z LENGTH --speed MM_S   a linear scan of the focus, recorded into a session file

Exit status: 0 done, 1 refused or failed (the reason is printed), 2 bad usage, 3 no daemon.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
import tomllib
from pathlib import Path

from niuts_daemon.errors import OperatorError
from niuts_daemon.operator.readback import describe

EXIT_REFUSED, EXIT_USAGE, EXIT_NO_DAEMON = 1, 2, 3


class CtlError(OperatorError):
    """The command could not be done; ``code`` is the exit status (refused, usage, no daemon)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class Connection:
    """A blocking NDJSON connection to the daemon."""

    def __init__(self, path: str, timeout: float = 10.0):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        try:
            self.sock.connect(path)
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise CtlError(f"no daemon at {path} ({exc.strerror}): is `niuts run` running?", EXIT_NO_DAEMON) from None
        except PermissionError:
            raise CtlError(
                f"{path}: permission denied (the socket's group decides who may connect)", EXIT_NO_DAEMON
            ) from None
        self.f = self.sock.makefile("rb")
        self.n = 0

    def send(self, cmd: str, **args) -> int:
        """Send one request (``cmd`` and its arguments) without waiting; returns its id."""
        self.n += 1
        self.sock.sendall((json.dumps({"id": self.n, "cmd": cmd, **args}) + "\n").encode())
        return self.n

    def read(self) -> dict:
        """The next line from the daemon (a reply or an event), decoded; CtlError when the daemon
        has closed the connection."""
        line = self.f.readline()
        if not line:
            raise CtlError("the daemon closed the connection", EXIT_NO_DAEMON)
        return json.loads(line)

    def call(self, cmd: str, **args) -> dict:
        """Send one request and wait for its reply (skipping other lines); the reply as it came,
        ``ok`` true or false."""
        rid = self.send(cmd, **args)
        while True:
            r = self.read()
            if r.get("id") == rid and "ok" in r:
                return r

    def close(self) -> None:
        """Close the connection."""
        self.sock.close()


def _socket_path(args) -> str:
    if args.socket:
        return args.socket
    if args.config:
        from niuts_daemon.config import load_config

        cfg = load_config(args.config)
        if cfg.control.socket:
            return cfg.control.socket
    from niuts_daemon.operator.server import default_socket_path

    return str(default_socket_path())


def _stop_connection(control_path: str) -> Connection | None:
    """The daemon's STOP socket beside its control socket (a thread of its own sends the enable
    off, whatever the event loop is doing); None when there is none or it does not answer, and
    the STOP goes to the control socket."""
    from pathlib import Path

    from niuts_daemon.operator.stop_socket import stop_socket_path

    p = stop_socket_path(Path(control_path))
    if not p.is_socket():
        return None
    try:
        return Connection(str(p))
    except CtlError:
        return None


def _check(r: dict) -> dict:
    if not r.get("ok"):
        e = r.get("error", {})
        raise CtlError(f"{e.get('message', 'failed')} [{e.get('code', '?')}]", EXIT_REFUSED)
    return r.get("result", {})


def _fmt(x, unit="", nd=2) -> str:
    return "-" if x is None else f"{x:.{nd}f}{unit}"


def render_status(s: dict) -> str:
    """The status as a few lines a person can follow during a treatment."""
    lines = []
    faults = ", ".join(f"{k} ({v})" for k, v in s.get("faults", {}).items()) or "none"
    power = describe(s.get("power", {}))  # as the module last reported it, or UNKNOWN
    lines.append(f"mode {s.get('mode')}   power {power}   faults: {faults}")
    lines.append(
        f"tracking {'on' if s.get('tracking') else 'off'}   following {'on' if s.get('following') else 'off'}   "
        f"watchdog {'ready' if s.get('watchdog_ready') else 'NOT READY'}"
    )
    for p in s.get("planes", []):
        lines.append(f"  plane {p['name']:<10} {p['state']:<12} correlation {_fmt(p.get('correlation'), nd=3)}")
    lim = s.get("limit_mm")
    err = s.get("servo_error_mm")
    lines.append(
        f"servo error {_fmt(err, ' mm')} (limit {_fmt(lim, ' mm', 1)})"
        + (f"   true error {_fmt(s['true_error_mm'], ' mm')}" if s.get("true_error_mm") is not None else "")
    )
    c = s.get("cycle_ms", {})
    cnt = s.get("counters", {})
    lines.append(
        f"cycle {_fmt(c.get('last'), ' ms')} (median {_fmt(c.get('median'))}, p99 {_fmt(c.get('p99'))}, "
        f"budget {_fmt(c.get('budget'), nd=1)})   cycles {cnt.get('cycles', 0)}, misses {cnt.get('deadline_misses', 0)}"
    )
    if s.get("verdict"):
        lines.append(f"power off because: {', '.join(s['verdict'])}")
    t = s.get("template")
    if t:
        lines.append(f"template: {t.get('phase')}" + (f" {t['progress'] * 100:.0f} %" if "progress" in t else ""))
    p = s.get("plan")
    if p and p.get("kind") == "absolute":
        lines.append(
            f"plan {p['name']!r} (absolute): spot {p['spot'] + 1}/{p['spots']} {p['phase']}, "
            f"{p['delivered_s']:.1f}/{p['duration_s']:.1f} s delivered, {p['done']}/{p['spots']} spots done"
            f"{'' if p['running'] else ' (not running)'}; {p['why']}; monitoring {p['monitor']}"
        )
    elif p:
        spot = (
            f"spot {p['spot'] + 1}/{p['spots']}, {p['dwell_s']:.1f}/{p['dwell_goal_s']:.1f} s"
            if p.get("spot") is not None
            else "complete"
        )
        lines.append(
            f"plan {p['name']!r}: {p['done']}/{p['spots']} spots done, {spot}{'' if p['running'] else ' (not running)'}"
        )
    m = s.get("motion")
    if m:
        why = f" ({m['why']})" if m.get("why") else ""
        lines.append(
            f"motion {m['kind']} {json.dumps(m['goal'])}: {m['phase']} {m['progress'] * 100:.0f} % "
            f"of {m['duration_s']:.1f} s{why}"
        )
    r = s.get("recording")
    if r:
        lines.append(
            f"recording {r['file']}: {r['cycles']} cycles, {r['frames']} frames, {r['frames_dropped']} dropped"
        )
    bad = [d for d in s.get("devices", []) if d["state"] not in ("active", "inactive")]
    for d in bad:
        lines.append(f"  device {d['name']}: {d['state']}" + (f" ({d['reason']})" if d.get("reason") else ""))
    return "\n".join(lines)


def _watch(conn: Connection, args) -> int:
    rid = conn.send("watch", hz=args.hz)
    tty = sys.stdout.isatty() and not args.json
    try:
        while True:
            r = conn.read()
            if r.get("id") != rid:
                continue
            if "ok" in r:
                _check(r)
                continue
            s = r.get("event", {})
            if args.json:
                print(json.dumps(s), flush=True)
            elif tty:
                sys.stdout.write("\x1b[H\x1b[2J" + time.strftime("%H:%M:%S ") + render_status(s) + "\n")
                sys.stdout.flush()
            else:
                print(render_status(s) + "\n", flush=True)
    except KeyboardInterrupt:
        return 0


def _template(conn: Connection, args) -> int:
    rois = [[int(v) for v in r.split(",")] for r in args.roi] if args.roi else None
    req = {"seconds": args.seconds}
    if rois:
        req["rois"] = rois
    rid = conn.send("template", **req)
    conn.sock.settimeout(args.seconds * 3 + 120)
    while True:
        r = conn.read()
        if r.get("id") != rid:
            continue
        if "ok" in r:
            _check(r)  # started
            continue
        if "progress" in r:
            p = r["progress"]
            if not args.json:
                bar = "#" * int(p["progress"] * 30)
                print(
                    f"\r{p['phase']:<10} [{bar:<30}] {p['progress'] * 100:3.0f} %  {p['frames']} frames",
                    end="",
                    file=sys.stderr,
                    flush=True,
                )
            continue
        if "done" in r:
            if not args.json:
                print(file=sys.stderr)
                for pl in r["done"]["planes"]:
                    print(
                        f"{pl['plane']}: {pl['method']} template {pl['size'][0]}x{pl['size'][1]} from {pl['frames']} frames, "
                        f"breathing {pl['breathing_hz']} Hz"
                        + (f", mask keeps {pl['mask_kept'] * 100:.0f} %" if "mask_kept" in pl else "")
                    )
            else:
                print(json.dumps(r["done"]))
            return 0


def _motion_request(args) -> dict:
    c = args.ctl_command
    req: dict = {}
    if c == "jog":
        req = {"axis": args.axis, "distance": args.distance}
    elif c == "move":
        req = {"pose": args.pose}
    elif c == "rotate":
        req = {"angle_deg": args.angle, "about": args.about}
    elif c == "scan":
        return {"axis": args.axis, "length_mm": args.length, "speed_mm_s": args.speed}
    if args.speed is not None:
        req["speed"] = args.speed
    return req


def _motion(conn: Connection, args) -> int:
    """A robot motion: started (or refused at once), its progress on stderr, then its end."""
    rid = conn.send(args.ctl_command, **_motion_request(args))
    conn.sock.settimeout(60.0)  # progress comes every 0.5 s while it moves
    shown = False
    while True:
        r = conn.read()
        if r.get("id") != rid:
            continue
        if "ok" in r:
            if not r["ok"] and shown and not args.json:
                print(file=sys.stderr)  # end the progress line before the reason
            _check(r)  # started; a refusal or a failure raises
            continue
        if "progress" in r:
            p = r["progress"]
            shown = True
            if not args.json:
                bar = "#" * int(p["progress"] * 30)
                print(
                    f"\r{p['phase']:<9} [{bar:<30}] {p['progress'] * 100:3.0f} %", end="", file=sys.stderr, flush=True
                )
            continue
        if "done" in r:
            d = r["done"]
            if args.json:
                print(json.dumps(d))
            else:
                print(file=sys.stderr)
                q = ", ".join(f"{k} {v:.3f}" for k, v in (d.get("q") or {}).items())
                print(f"{d['kind']}: done in {d['elapsed_s']:.2f} s; joints {q}")
                if d.get("recording"):
                    print(f"recording: {d['recording'].get('file')}")
            return 0


def _load_plan(path: str) -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CtlError(f"{path}: {exc.strerror}", EXIT_USAGE) from None
    try:
        d = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise CtlError(f"{path}: not a plan ({exc})", EXIT_USAGE) from None
    if not isinstance(d, dict) or "spots" not in d:
        raise CtlError(f"{path}: a plan has a list of spots (offset_mm, level, dwell_s)", EXIT_USAGE)
    if "format" in d:  # an absolute plan (niuts plan make): what the daemon checks and runs, rounded to fit a request
        if not isinstance(d["spots"], list) or not all(isinstance(s, dict) for s in d["spots"]):
            raise CtlError(f"{path}: an absolute plan's spots are tables", EXIT_USAGE)
        keep = ("focus_mm", "level", "duration_s", "cooling_s", "pose", "joints", "plane")
        spots = [{k: _round(s[k]) for k in keep if k in s} for s in d["spots"]]
        req = {"name": d.get("name", p.stem), "format": d["format"], "version": d.get("version"), "spots": spots}
        if d.get("volume"):  # the planning scan: a path the daemon opens, so absolute (relative: to the plan file)
            req["volume"] = str((p.parent / str(d["volume"])).resolve())
        return req
    return {"name": d.get("name", p.stem), "spots": d["spots"]}


def _round(v):
    if isinstance(v, float):
        return round(v, 6)
    if isinstance(v, list):
        return [_round(x) for x in v]
    return v


def build_parser(sub) -> None:
    """Add ``niuts ctl`` and its commands to the CLI's subparsers ``sub``."""
    ctl = sub.add_parser(
        "ctl",
        help="drive a running daemon over its control socket",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ctl.add_argument("--socket", help="control socket path (default: from --config, else the runtime directory)")
    ctl.add_argument("--config", help="the daemon's configuration file (for its socket path)")
    ctl.add_argument("--json", action="store_true", help="print replies as JSON (for scripts)")
    cs = ctl.add_subparsers(dest="ctl_command", required=True, metavar="COMMAND")
    cs.add_parser("status", help="the state")
    w = cs.add_parser("watch", help="a live view")
    w.add_argument("--hz", type=float, default=5.0)
    t = cs.add_parser("template", help="record the pre-operative clip and build the robust template")
    t.add_argument("--seconds", type=float, default=30.0)
    t.add_argument(
        "--roi", action="append", metavar="X,Y,W,H", help="per plane, in order (default: the configured ROIs)"
    )
    for name in ("track", "follow", "record"):
        p = cs.add_parser(name, help=f"{name} on or off")
        p.add_argument("on", choices=["on", "off"])
    p = cs.add_parser("plan", help="load a treatment plan file (relative, or absolute: niuts plan make)")
    p.add_argument("file")
    p = cs.add_parser("plan-record", help="the absolute plan's delivered spots (niuts plan evaluate --delivered)")
    p.add_argument("--out", metavar="FILE", help="write it to FILE (JSON) instead of printing it")
    for name, h in (
        ("arm", "arm (first step)"),
        ("fire", "fire (second step): irradiation may start"),
        ("stop", "stop irradiation now"),
        ("ack", "acknowledge latched faults"),
        ("shutdown", "stop the daemon"),
    ):
        cs.add_parser(name, help=h)
    sp = "a lower speed: mm/s of the focus, deg/s of a turn, the joint's units/s for a joint"
    p = cs.add_parser("home", help="the robot to its configured home")
    p.add_argument("--speed", type=float, help=sp)
    p = cs.add_parser("jog", help="one joint, or the focus along a base axis, by a distance")
    p.add_argument("axis", help="a joint name (J1..J5, X, Y, Z) or the focus's x, y, z")
    p.add_argument("distance", type=float, help="mm, or deg for a rotary joint")
    p.add_argument("--speed", type=float, help=sp)
    p = cs.add_parser("move", help="to a pose: THETA X Y Z PHI (5-DOF) or the focus X Y Z (xyz stage)")
    p.add_argument("pose", type=float, nargs="+")
    p.add_argument("--speed", type=float, help=sp)
    p = cs.add_parser("rotate", help="the beam about the fixed focus (5-DOF: J1 or theta)")
    p.add_argument("angle", type=float, help="deg")
    p.add_argument("--about", choices=["phi", "theta"], default="phi", help="phi: J1 (default), theta: the beam angle")
    p.add_argument("--speed", type=float, help="deg/s")
    p = cs.add_parser("scan", help="a linear scan of the focus, recorded (frames and joints) into a session file")
    p.add_argument("axis", choices=["x", "y", "z"])
    p.add_argument("length", type=float, help="mm (negative: the other way)")
    p.add_argument("--speed", type=float, required=True, help="mm/s of the focus")
    ctl.set_defaults(func=run)


def run(args) -> int:
    """Carry out one ``niuts ctl`` command; returns the exit status (see the module docstring)."""
    path = _socket_path(args)
    try:
        conn = _stop_connection(path) if args.ctl_command == "stop" else None
        conn = conn or Connection(path)
    except CtlError as exc:
        print(f"niuts ctl: {exc}", file=sys.stderr)
        return exc.code
    try:
        c = args.ctl_command
        if c == "watch":
            return _watch(conn, args)
        if c == "template":
            return _template(conn, args)
        if c in ("home", "jog", "move", "rotate", "scan"):
            return _motion(conn, args)
        if c in ("track", "follow", "record"):
            res = _check(conn.call(c, on=args.on == "on"))
        elif c == "plan":
            res = _check(conn.call("plan", **_load_plan(args.file)))
        elif c == "plan-record":
            res = _check(conn.call("plan_record"))
            if args.out:
                Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
                res = {"out": args.out, "spots": len(res.get("spots", [])), "phase": res.get("phase")}
        elif c == "ack":
            res = _check(conn.call("acknowledge"))
        else:
            res = _check(conn.call(c))
        if args.json:
            print(json.dumps(res))
        elif c == "status":
            print(render_status(res))
        else:
            print(f"{c}: ok" + (f" {json.dumps(res)}" if res else ""))
        return 0
    except CtlError as exc:
        print(f"niuts ctl: {c}: {exc}", file=sys.stderr)
        return exc.code
    except (OSError, TimeoutError) as exc:
        print(f"niuts ctl: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    finally:
        conn.close()


__all__ = ["Connection", "render_status", "build_parser", "run"]
