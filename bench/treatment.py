#!/usr/bin/env python3
"""A whole treatment in `niuts sim room`, per breathing amplitude and frame rate, judged from the room's side.

Per case: ``niuts sim room`` (every device on its real transport) and ``niuts run`` as processes,
driven through the control socket as an operator would: the pre-operative clip and the robust
template, tracking, following, a session recording (per-cycle numbers; frames rarely), a plan
of one spot on the target with a dwell longer than the run, arm and fire, then ``--fire-s``
seconds fired with no fault injected. A fault the daemon latches on its own is acknowledged
and fired again (as an operator would; the pause counts against the duty). Figures
(:mod:`treatment_figures`): duty, delivered vs planned energy, the true focus-to-tissue error
while power is on, the servo error over the fired window, the estimate against the truth,
faults latched per minute, and the time power was off per reason.

    python bench/treatment.py --json bench/results/treatment.json
    python bench/treatment.py --amplitudes 15 --rates 30 --fire-s 30      # one short case

The case's room configuration is ``--config`` (default ``examples/sim-room.toml``) with the
breathing scaled to the amplitude along the body axis (``[A, 0.1 A, 0.4 A]`` mm peak to peak
along x, y, z, as ``bench/servo.py``), the frame rate set, and the servo gain of that rate
(``--gain15``, ``--gain30``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

# `python bench/X.py` puts bench/ first on sys.path, where bench/safety.py would shadow the
# `safety` package: drop that folder and import the figures by path
HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
REPO = HERE.parent

import importlib.util  # noqa: E402

import tomli_w  # noqa: E402

from niuts_daemon.operator.client import Connection  # noqa: E402
from niuts_daemon.stats import write_json  # noqa: E402

_spec = importlib.util.spec_from_file_location("treatment_figures", HERE / "treatment_figures.py")
figures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(figures)

LEVEL = 0.5


def room_config(
    base: Path,
    amplitude_mm: float,
    rate_hz: float,
    gain: float,
    out: Path,
    target: dict,
    feed_forward: bool,
    service: dict,
    lead_ff_s: float = 0.0,
    render_fifo: int = 0,
) -> Path:
    """The case's room configuration: the base file with this breathing, frame rate, gain,
    power law (``target``: keys of ``[target]``), servo feed-forward and the renderer's
    scheduling (``[sim] render_fifo``)."""
    d = tomllib.loads(base.read_text())
    d["target"].update(target)
    d["servo"]["feed_forward"] = feed_forward
    if feed_forward:  # its step times the command for the drive's period: lead_s is only a delay beyond it
        d["servo"]["lead_s"] = lead_ff_s
    d["service"].update(service)
    d["sim"]["breathing_pp_mm"] = [amplitude_mm, amplitude_mm * 0.1, amplitude_mm * 0.4]
    d["sim"]["render_fifo"] = render_fifo
    d["service"]["frame_rate_hz"] = rate_hz
    d["servo"]["gain"] = gain
    d["recording"]["frames_every"] = 1000  # the per-cycle numbers are what is wanted; frames cost the writer
    out.write_text(tomli_w.dumps(d))
    return out


def _sched(prio: int, reset_on_fork: bool = False) -> list[str]:
    """The command prefix for SCHED_FIFO at ``prio`` (0: normal scheduling); ``reset_on_fork``:
    its children start at normal scheduling (systemd's ``CPUSchedulingResetOnFork=yes``)."""
    return ["chrt", "-f", *(["-R"] if reset_on_fork else []), str(prio)] if prio > 0 else []


class Case:
    """One treatment: the room and the daemon as processes, and the operator's connection."""

    def __init__(self, work: Path, cfg: Path, fifo: int = 0, room_fifo: int = 0):
        self.work = work
        self.fifo = fifo
        self.room = subprocess.Popen(
            _sched(room_fifo)
            + [sys.executable, "-m", "niuts_daemon.cli", "sim", "room", "--dir", str(work), "--config", str(cfg)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=open(work / "room.log", "w"),
            text=True,
        )
        self.info = json.loads(self.room.stdout.readline())
        try:
            self._start_daemon()
        except RuntimeError:
            self.close()
            raise

    def _start_daemon(self) -> None:
        work = self.work
        self.daemon = subprocess.Popen(
            # as systemd/niuts.service runs it: FIFO with reset-on-fork (without it the session
            # writer's process spent its start-up at the loop's priority: a silent cycle of 80 ms)
            _sched(self.fifo, reset_on_fork=True)
            + [sys.executable, "-m", "niuts_daemon.cli", "run", "--config", self.info["config"]],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=open(work / "daemon.log", "w"),
        )
        t_end = time.monotonic() + 90
        while True:
            if self.daemon.poll() is not None:
                raise RuntimeError(f"daemon exited {self.daemon.returncode}: see {work / 'daemon.log'}")
            try:
                self.c = Connection(self.info["control_socket"], timeout=120)
                break
            except Exception:
                if time.monotonic() > t_end:
                    raise RuntimeError("the daemon never opened its control socket") from None
                time.sleep(0.2)

    def call(self, cmd: str, **args) -> dict:
        """One request over the control socket; its reply."""
        return self.c.call(cmd, **args)

    def ok(self, cmd: str, **args) -> dict:
        """One request that must succeed; its result (RuntimeError with the daemon's reason)."""
        r = self.call(cmd, **args)
        if not r["ok"]:
            raise RuntimeError(f"{cmd}: {r['error']['message']}")
        return r["result"]

    def status(self) -> dict:
        """The daemon's status."""
        return self.ok("status")

    def template(self, seconds: float) -> float:
        """The pre-operative clip and the robust template; the time of its reference frame, where
        the tracked tissue was under the ROIs (CLOCK_MONOTONIC)."""
        rid = self.c.send("template", seconds=seconds)
        while True:
            r = self.c.read()
            if r.get("id") != rid:
                continue
            if r.get("ok") is False:
                raise RuntimeError(f"template: {r['error']['message']}")
            if "done" in r:
                return float(r["done"]["reference_t"])

    def refire(self) -> bool:
        """After a latched fault: acknowledge, follow again, arm and fire. True when fired."""
        s = self.status()
        if s["faults"]:
            self.call("acknowledge")
        if not self.status()["following"]:
            self.call("follow", on=True)
        if self.call("arm")["ok"]:
            return bool(self.call("fire")["ok"])
        return False

    def close(self) -> None:
        """SIGTERM to the daemon, quit to the room (killed when they do not go)."""
        if getattr(self, "daemon", None) is not None and self.daemon.poll() is None:
            self.daemon.send_signal(signal.SIGTERM)
            try:
                self.daemon.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
        if self.room.poll() is None:
            try:
                self.room.stdin.write("quit\n")
                self.room.stdin.flush()
                self.room.wait(timeout=20)
            except (OSError, subprocess.TimeoutExpired):
                self.room.kill()


def run_case(args, amplitude: float, rate: float) -> dict:
    """One whole treatment at this breathing amplitude and frame rate; its figures."""
    name = f"breath{amplitude:g}_fps{rate:g}_{args.power_law}{'_ff' if args.feed_forward else ''}{f'_late{args.late_tolerance}' if args.late_tolerance else ''}"
    work = Path(args.dir) / name
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    gain = args.gain15 if rate <= 20 else args.gain30
    service = {"late_tolerance": args.late_tolerance}
    target = {"power_law": args.power_law}
    if args.power_law == "predicted":
        target.update(
            confidence=args.confidence,
            model_margin_mm=args.model_margin_mm,
            uncertainty_span_s=args.uncertainty_span_s,
        )
    cfg = room_config(
        Path(args.config),
        amplitude,
        rate,
        gain,
        work / "room-config.toml",
        target,
        args.feed_forward,
        service,
        args.lead_ff_s,
        args.render_fifo,
    )
    budget_ms = float(tomllib.loads(cfg.read_text())["service"]["cycle_budget_ms"])
    load = os.getloadavg()
    for attempt in range(3):  # a loaded machine can time out a drive's SDO at start-up
        try:
            case = Case(work, cfg, args.fifo, args.room_fifo)
            break
        except RuntimeError as exc:
            print(f"{name}: start attempt {attempt + 1}: {exc}", file=sys.stderr, flush=True)
            time.sleep(2.0)
    else:
        raise RuntimeError(f"{name}: the room and the daemon did not start in 3 attempts")
    refires = 0
    try:
        clip_t = None
        for attempt in range(args.template_tries):  # a loaded machine's frame gaps can lose T_org in the clip
            try:
                clip_t = case.template(args.template_s)
                break
            except RuntimeError as exc:
                print(f"{name}: template attempt {attempt + 1}: {exc}", file=sys.stderr, flush=True)
        if clip_t is None:
            raise RuntimeError(f"{name}: no template in {args.template_tries} attempts")
        case.ok("track", on=True)
        for attempt in range(10):  # what the machine latched while the template was built, acknowledged
            case.call("acknowledge")  # (again while a drive still reports its cause: its reset is refused then)
            r = case.call("follow", on=True)
            if r.get("ok"):
                break
            if attempt == 9:
                raise RuntimeError(f"follow: {r['error']['message']}")
            time.sleep(0.5)
        time.sleep(args.settle_s)
        rec = case.ok("record", on=True)["recording"]["file"]
        # dwell counts only while power is on, so the plan outlasts the run; 600 s is a spot's longest dwell
        n_spots = int(args.fire_s // 600) + 1
        spot = {"offset_mm": [0.0, 0.0, 0.0], "level": LEVEL, "dwell_s": 600.0}
        case.ok("plan", name=name, spots=[spot] * n_spots)
        t_fire = None
        for _ in range(50):
            if case.refire():
                t_fire = time.monotonic()
                break
            time.sleep(0.3)
        if t_fire is None:
            raise RuntimeError(f"could not fire: {json.dumps(case.status())[:800]}")
        roots = {"room": case.room.pid, "daemon": case.daemon.pid}
        cpu_before = figures.cpu_snapshot(roots)
        t_end = t_fire + args.fire_s
        while (now := time.monotonic()) < t_end:
            if case.status()["mode"] == "DISARMED":  # a fault latched on its own: the operator fires again
                refires += case.refire()
            time.sleep(min(0.2, max(0.0, t_end - now)))
        cpu_after = figures.cpu_snapshot(roots)
        cpu_s = time.monotonic() - t_fire
        case.ok("stop")
        t_stop = time.monotonic()
        case.ok("record", on=False)
        summary = case.status()
    finally:
        case.close()
    window = (t_fire, t_stop)
    module = figures.read_jsonl(case.info["module_log"])
    truth = figures.read_jsonl(case.info["truth"])
    records = [e for p in sorted((work / "records").glob("treatment-*.jsonl")) for e in figures.read_jsonl(p)]
    shift = figures.tissue_shift(truth, clip_t)
    errs, on = figures.true_errors(truth, shift, window)
    from niuts_daemon.records.session import read_session

    session = read_session(rec)
    cycles = session["cycles"]
    from_records = figures.faults_and_off_reasons(records, window)
    out = {
        "case": name,
        "breathing_pp_mm": amplitude,
        "frame_rate_hz": rate,
        "servo_gain": gain,
        "target": target,
        "feed_forward": args.feed_forward,
        "late_tolerance": args.late_tolerance,
        "fifo": {"daemon": args.fifo, "room": args.room_fifo, "render": args.render_fifo},
        **figures.duty_and_energy(module, window, LEVEL),
        "true_error_on_mm": figures.distribution(errs[on]),
        "on_frames_over_limit": int((errs[on] > args.limit_mm).sum()),
        "servo_error_true_mm": figures.distribution(errs),
        "servo_error_estimate_mm": figures.distribution(
            [
                e
                for t, e in zip(cycles["t"], cycles["servo_error_mm"], strict=True)
                if window[0] <= t <= window[1] and e == e
            ]
        ),
        "estimate_vs_truth": figures.estimate_vs_truth(cycles, truth, shift, window, 2.0 / rate),
        **from_records,
        # why power was off, from every cycle's verdict (the record's power lines name only the
        # reason an off started with); the record's own figure is kept beside it
        **figures.off_reasons_from_cycles(cycles, session["verdicts"], window),
        "record_off_s_by_reason": from_records["off_s_by_reason"],
        "refires": refires,
        "cycle": figures.stage_profile(cycles, window, budget_ms),
        "cpu_percent_of_a_core": figures.cpu_shares(cpu_before, cpu_after, cpu_s),
        "loadavg_at_start": load,
        "cycle_ms_p99_at_end": summary.get("cycle_ms", {}).get("p99"),
    }
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return out


def print_profile(r: dict) -> None:
    """Where one case's cycle time and cores went (after its row)."""
    c = r.get("cycle") or {}
    st = c.get("stages", {})

    def q(d):
        return "-" if not d or d.get("median") is None else f"{d['median']:.1f}/{d['p99']:.1f}"

    if st:
        print(
            "  stages wall/cpu ms median/p99: "
            + "; ".join(
                f"{k} {q(v['wall_ms'])}" + (f" cpu {q(v['cpu_ms'])}" if "cpu_ms" in v else "") for k, v in st.items()
            ),
            flush=True,
        )
        late = c["late"]
        print(
            f"  late cycles {late['n']} of {c['cycles']}: cpu {q(late['cpu_ms'])} ms, not running {q(late['not_running_ms'])} ms,"
            f" held up in {late['held_up_in']}",
            flush=True,
        )
    shares = r.get("cpu_percent_of_a_core") or {}
    print("  cpu % of a core: " + ", ".join(f"{k} {v}" for k, v in list(shares.items())[:10]), flush=True)


def print_row(r: dict) -> None:
    """One case as a Markdown table row."""
    e = r["true_error_on_mm"]

    def f(x, p=3):
        return "-" if x is None else f"{x:.{p}f}"

    print(
        f"| {r['breathing_pp_mm']:g} mm | {r['frame_rate_hz']:g} | {100 * r['duty']:.1f} | {100 * r['energy_ratio']:.1f} "
        f"| {f(e['median'])} | {f(e['p99'])} | {f(e['max'])} | {r['on_frames_over_limit']} "
        f"| {f(r['servo_error_true_mm']['median'])} | {f(r['servo_error_true_mm']['p99'])} "
        f"| {r['faults_per_min']:.2f} | {', '.join(f'{k} {v:.1f}s' for k, v in list(r['off_s_by_cause'].items())[:3])} |",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the cases, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--amplitudes", default="10,15,25", help="breathing peak to peak along the body axis, mm (comma list)"
    )
    ap.add_argument("--rates", default="15,30", help="frame rates, frames/s (comma list)")
    ap.add_argument("--fire-s", type=float, default=120.0, help="time fired per case, s")
    ap.add_argument("--template-s", type=float, default=30.0, help="the pre-operative clip, s")
    ap.add_argument("--template-tries", type=int, default=3, help="pre-operative clips to try before giving up")
    ap.add_argument("--settle-s", type=float, default=5.0, help="following before the recording and the fire, s")
    ap.add_argument("--config", default=str(REPO / "examples" / "sim-room.toml"), help="the room configuration to vary")
    ap.add_argument("--gain15", type=float, default=0.4, help="servo gain per cycle at 15 frames/s")
    ap.add_argument("--gain30", type=float, default=0.7, help="servo gain per cycle at 30 frames/s")
    ap.add_argument("--power-law", choices=("margin", "predicted"), default="margin", help="target.power_law")
    ap.add_argument("--confidence", type=float, default=0.9, help="predicted law: the residual quantile")
    ap.add_argument("--model-margin-mm", type=float, default=0.5, help="predicted law: the margin no residual shows")
    ap.add_argument(
        "--uncertainty-span-s",
        type=float,
        default=5.0,
        help="predicted law: no power after a (re)start until its moves span this long, s (the daemon's default 5)",
    )
    ap.add_argument(
        "--feed-forward", action="store_true", help="servo.feed_forward: the predicted velocity fed forward"
    )
    ap.add_argument("--lead-ff-s", type=float, default=0.0, help="servo.lead_s with --feed-forward, s")
    ap.add_argument("--late-tolerance", type=int, default=0, help="service.late_tolerance (0: every late one latches)")
    ap.add_argument(
        "--fifo",
        type=int,
        default=0,
        help="run the daemon at SCHED_FIFO PRIO with reset-on-fork, as systemd/niuts.service does (0: normal)",
    )
    ap.add_argument(
        "--room-fifo",
        type=int,
        default=0,
        help="run the room's devices at SCHED_FIFO PRIO (the renderer drops back to normal scheduling): dedicated hardware does not wait",
    )
    ap.add_argument(
        "--render-fifo",
        type=int,
        default=0,
        help="the room's renderer (the scanner) at SCHED_FIFO PRIO, below the daemon's (0: normal scheduling)",
    )
    ap.add_argument("--limit-mm", type=float, default=1.5, help="the error limit the on-frames are judged by, mm")
    ap.add_argument("--dir", default="/tmp/niuts-treatment", help="work folder (one subfolder per case)")
    ap.add_argument("--keep", action="store_true", help="keep each case's room folder (logs, truth, records)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    try:
        amps = [float(x) for x in args.amplitudes.split(",")]
        rates = [float(x) for x in args.rates.split(",")]
    except ValueError:
        ap.error(f"--amplitudes and --rates are comma lists of numbers (got {args.amplitudes!r}, {args.rates!r})")
    if args.fire_s <= 0 or any(a <= 0 for a in amps) or any(r <= 0 for r in rates):
        ap.error("--fire-s, --amplitudes and --rates must be positive")
    print(
        "| breathing | fps | duty % | energy % | true err on median mm | p99 mm | max mm | on frames > limit "
        "| servo err median mm | p99 mm | faults / min | off (top causes) |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    results = []
    for rate in rates:
        for amp in amps:
            r = run_case(args, amp, rate)
            results.append(r)
            print_row(r)
            print_profile(r)
    if args.json:
        write_json(
            args.json,
            {
                "cases": results,
                "fire_s": args.fire_s,
                "config": args.config,
                "load": os.getloadavg(),
                "cpus": os.cpu_count(),
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
