"""End to end: the simulated treatment room and the daemon as separate processes, every device
on its real transport (CiA 402 over slcan on a pty, SCL on a pty, the focus UART on a pty,
Modbus TCP, OpenIGTLink), a whole treatment driven through the control socket, and the
checks made from the room's side: its output module's log and its ground truth. A pyigtl client
(3D Slicer's view) is connected while the plan runs, and what it receives is checked against the
same ground truth.

The daemon runs on timing limits relaxed for a loaded 2-core machine (tests.helpers.timing): this
test is about what the system does; bench/safety.py times the off paths at the real limits."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from niuts_daemon.operator.client import Connection
from tests.helpers.igtl_truth import errors_against_truth
from tests.helpers.timing import patient_timing
from tests.paths import REPO

pytestmark = pytest.mark.timeout(600)

LIMIT_MM = 1.5  # the default target is a stone
SPOTS = [[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [0.0, 0.6, 0.0]]


ROOM_CONFIG = REPO / "examples" / "sim-room.toml"  # 15 frames/s, 25 ms budget: the room and the daemon share 2 cores


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _complete_lines(text: str) -> list[dict]:
    """The JSON lines of a log the room is still appending to: a last line without its newline
    is one being written (a CI run read half of one), not a record yet."""
    lines = text.split("\n")
    return [json.loads(x) for x in lines[:-1] if x.strip()]


class Room:
    def __init__(
        self, workdir: Path, streaming_port: int | None = None, patient: bool = True, config: Path = ROOM_CONFIG
    ):
        self.dir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        cfg = config
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "niuts_daemon.cli", "sim", "room", "--dir", str(workdir), "--config", str(cfg)],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.info = json.loads(self.proc.stdout.readline())
        # the daemon's configuration, as the room wrote it: its timing limits relaxed for a loaded
        # machine (tests.helpers.timing; ``patient``), and its OpenIGTLink server on, for a client
        cfg_path = Path(self.info["config"])
        d = tomllib.loads(cfg_path.read_text())
        if streaming_port is not None:
            d["streaming"] = {"enabled": True, "host": "127.0.0.1", "port": streaming_port}
        cfg_path.write_text(tomli_w.dumps(patient_timing(d) if patient else d))

    def inject(self, fault: str, arg=None) -> float:
        self.proc.stdin.write(f"{fault} {arg if arg is not None else ''}\n")
        self.proc.stdin.flush()
        while True:
            r = json.loads(self.proc.stdout.readline())
            if r.get("injected") == fault:
                return r["t"]
            assert "error" not in r, r

    def module_log(self) -> list[dict]:
        return _complete_lines(Path(self.info["module_log"]).read_text())

    def truth(self) -> list[dict]:
        return _complete_lines(Path(self.info["truth"]).read_text())

    def power_on_at(self, t: float) -> bool:
        before = [e for e in self.module_log() if e["t"] <= t]
        return bool(before) and before[-1]["enable"] and before[-1]["level"] > 0

    def off_after(self, t: float, timeout: float = 3.0) -> float | None:
        e = self.off_entry_after(t, timeout)
        return e["t"] if e is not None else None

    def off_entry_after(self, t: float, timeout: float = 3.0) -> dict | None:
        """The module's first power-off entry at or after t (its "why": a write, or its host watchdog)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for e in self.module_log():
                if e["t"] >= t and not (e["enable"] and e["level"] > 0):
                    return e
            time.sleep(0.01)
        return None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class Daemon:
    def __init__(self, room: Room, log: Path):
        self.log = open(log, "a")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "niuts_daemon.cli", "run", "--config", room.info["config"]],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=self.log,
        )
        self.sock = room.info["control_socket"]
        t_end = time.monotonic() + 60
        while True:
            assert self.proc.poll() is None, f"daemon exited {self.proc.returncode}: {Path(log).read_text()[-3000:]}"
            assert time.monotonic() < t_end, "daemon never opened its control socket"
            try:
                self.c = Connection(self.sock, timeout=60)
                break
            except Exception:
                time.sleep(0.2)
        self.wait_for(lambda s: s["cycle_ms"]["last"] is not None, 30, "no cycle")

    def call(self, cmd: str, **args) -> dict:
        return self.c.call(cmd, **args)

    def ok(self, cmd: str, **args) -> dict:
        r = self.call(cmd, **args)
        assert r["ok"], (cmd, r)
        return r["result"]

    def status(self) -> dict:
        return self.ok("status")

    def wait_for(self, pred, timeout: float, what: str) -> dict:
        t_end = time.monotonic() + timeout
        while True:
            s = self.status()
            if pred(s):
                return s
            assert time.monotonic() < t_end, f"{what}: {json.dumps(s)[:1500]}"
            time.sleep(0.1)

    def recover(self) -> None:
        """The operator acknowledges whatever latched (faulted drives are reset), again while
        a drive still reports its cause (a drive's fault reset is refused while it lasts)."""
        for _ in range(10):
            r = self.ok("acknowledge")
            if not r["devices_not_recovered"]:
                return
            time.sleep(0.5)
        raise AssertionError(r)

    def settle(self, timeout: float = 60.0) -> dict:
        """Follow until both planes track and the servo error is under half the limit; a fault
        that a loaded 2-core machine latches on the way (a late frame, a drive's heartbeat) is
        acknowledged and following turned on again, as an operator would."""
        t_end = time.monotonic() + timeout
        while True:
            s = self.status()
            if s["faults"] or not s["following"]:
                self.recover()
                self.call("follow", on=True)
            elif (
                all(p["state"] == "tracking" for p in s["planes"])
                and s["servo_error_mm"] is not None
                and s["servo_error_mm"] < LIMIT_MM / 2
            ):
                return s
            assert time.monotonic() < t_end, f"tracking never settled: {json.dumps(s)[:1500]}"
            time.sleep(0.2)

    def irradiate(self, timeout: float = 30.0, until_plan_done: bool = False) -> dict:
        """Acknowledge, arm and fire as an operator would, again after any fault a loaded
        machine latches on the way (a late frame), until the output is on (or, with
        ``until_plan_done``, the plan completed on the way: there is nothing left to fire)."""
        t_end = time.monotonic() + timeout
        last = None
        while time.monotonic() < t_end:
            s = self.status()
            if s["power"]["enable"] and s["power"]["level"] > 0:
                return s
            if until_plan_done and s["plan"] is not None and s["plan"]["done"] >= s["plan"]["spots"]:
                return s
            if s["mode"] == "DISARMED":
                if s["faults"]:
                    self.call("acknowledge")
                    if not s["following"]:
                        self.call("follow", on=True)
                last = self.call("arm")
            if self.status()["mode"] == "ARMED":
                last = self.call("fire")
            time.sleep(0.3)
        raise AssertionError(f"power never came on: {last} {json.dumps(self.status())[:1500]}")

    def template(self) -> dict:
        """The pre-operative clip and the robust template (5 breaths: the build needs 3 whole
        ones), as the operator records it: again, up to five times, when it is refused (the
        untuned patient's lateral plane sees the target in about a third of each breath; T_org
        is cut at the breathing's rest, where it is in the plane, yet a clip can still see it
        in under the 20 % the build needs)."""
        for attempt in range(5):
            rid = self.c.send("template", seconds=20)
            progress, done, refused = [], None, None
            while done is None and refused is None:
                r = self.c.read()
                if r.get("id") != rid:
                    continue
                if "ok" in r and not r["ok"]:
                    assert r["error"]["code"] == "refused" and attempt < 4, r
                    refused = r
                progress += [r["progress"]] if "progress" in r else []
                done = r.get("done")
            if done is not None:
                break
        print(f"template: {attempt + 1} recording(s); reference {done['reference']}")
        assert progress and progress[-1]["phase"] == "building"
        assert [p["plane"] for p in done["planes"]] == ["center", "lateral"]
        assert all(p["method"] == "robust" for p in done["planes"])
        return done

    def fire_absolute_plan(self, timeout: float, need_tracking: bool = True) -> None:
        """Arm and fire a loaded absolute plan until its phase is done, again after a fault this
        machine's load latched (acknowledged: the plan resumes). ``need_tracking``: fire only
        while every plane tracks (with ``target.plan_reference = "spot"`` tracking need not hold
        here: a plan paused on its way is off its template, and each spot takes its own
        reference once settled)."""
        t_end = time.monotonic() + timeout
        while True:
            s = self.status()
            assert time.monotonic() < t_end, json.dumps({k: s[k] for k in ("mode", "faults", "plan", "verdict")})
            if s["plan"]["phase"] == "done":
                return
            if s["mode"] == "DISARMED":
                if s["faults"]:
                    self.recover()
                elif not need_tracking or all(p["state"] == "tracking" for p in s["planes"]):
                    self.call("arm")
                    self.call("fire")
            time.sleep(0.3)

    def run_plan(self, spots: list, timeout: float = 150.0) -> dict:
        """Load a plan of 1 s spots at these offsets, fire it, and wait until every spot is
        done (a fault that interrupts it is acknowledged and the plan fired again)."""
        self.ok("plan", name="e2e", spots=[{"offset_mm": o, "level": 0.5, "dwell_s": 1.0} for o in spots])
        self.irradiate()
        t_end = time.monotonic() + timeout  # 1 s of dwell a spot; a loaded machine's faults interrupt it
        while (s := self.status())["plan"]["done"] < len(spots):
            assert time.monotonic() < t_end, f"plan not completed: {json.dumps(s)[:1500]}"
            if s["mode"] == "DISARMED":  # a fault interrupted it: the operator acknowledges and fires again
                self.irradiate(until_plan_done=True)
            time.sleep(0.1)
        s = self.wait_for(lambda s: not s["power"]["enable"], 5, "power stayed on after the plan")
        print("after the plan: cycle_ms", s["cycle_ms"], "counters", s["counters"])
        return s

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


def _records(room: Room) -> list[list[dict]]:
    out = []
    for p in sorted((room.dir / "records").glob("treatment-*.jsonl")):
        out.append([json.loads(x) for x in p.read_text().splitlines() if x.strip()])
    return out


def off_target_check(room: Room, done: dict, spots: list, limit_mm: float = LIMIT_MM) -> list[float]:
    """Nothing irradiated off target: whenever the room's output was on, the focus was within
    the limit of the target (or of a spot of the plan). The target is the tissue under the
    ROIs in the clip's reference frame, which was then at the focus (the robot still at home);
    it moves with the phantom's breathing from there. Returns that shift (tracked tissue minus
    the room's target), mm."""
    truth = [x for x in room.truth() if "target" in x and x["target"] is not None]
    t1 = done["reference_t"]
    at_t1 = min(truth, key=lambda x: abs(x["t"] - t1))
    shift = [f - g for f, g in zip(at_t1["focus"], at_t1["target"], strict=True)]
    on = [x for x in truth if x["enable"] and x["level"] > 0]
    assert len(on) > 30, f"too little irradiation to judge ({len(on)} frames on)"
    aims = [*spots, [0.0, 0.0, 0.0]]

    def off_target(x) -> float:
        tissue = [a + b for a, b in zip(x["target"], shift, strict=True)]
        return min(math.dist(x["focus"], [a + b for a, b in zip(tissue, o, strict=True)]) for o in aims)

    errs = sorted(off_target(x) for x in on)
    worst = errs[-1]
    print(f"power on in {len(on)} frames: off target median {errs[len(errs) // 2]:.2f}, max {worst:.2f} mm")
    assert worst <= limit_mm, f"irradiated {worst:.2f} mm off target (median {errs[len(errs) // 2]:.2f} mm)"
    return shift


def test_a_whole_treatment_through_the_control_socket_with_faults(tmp_path):
    igtl_port = free_port()
    room = Room(tmp_path / "room", streaming_port=igtl_port)
    igtl_out = tmp_path / "igtl.jsonl"
    log = tmp_path / "daemon.log"
    d = None
    try:
        d = Daemon(room, log)
        s = d.status()
        assert s["mode"] == "DISARMED" and not s["power"]["enable"]
        assert {x["name"].split("(")[0] for x in s["devices"]} >= {"power:modbus", "axis:X", "axis:Y", "axis:Z"}

        done = d.template()
        d.ok("track", on=True)
        d.settle()

        # a plan of three spots around the target, recorded, with 3D Slicer's view (pyigtl in a
        # process of its own) connected while it runs
        rec = d.ok("record", on=True)["recording"]["file"]
        igtl = subprocess.Popen(
            [sys.executable, "-m", "tests.helpers.igtl_client", str(igtl_port), "8", str(igtl_out)], cwd=REPO
        )
        s = d.run_plan(SPOTS)
        assert s["mode"] == "DISARMED" and s["plan"]["done"] == 3 and not s["plan"]["running"]
        recorded = d.ok("record", on=False)["recording"]
        assert recorded["cycles"] > 30 and recorded["frames"] > 0 and recorded["error"] is None
        assert igtl.wait(timeout=90) == 0, igtl_out.read_text()[-500:]

        # faults, each while irradiating; power must go off each time, seen from the room
        d.ok("plan", name="faults", spots=[{"offset_mm": [0, 0, 0], "level": 0.4, "dwell_s": 600}])
        offs = {}
        for fault, arg in (("contact_loss", 1.5), ("drive_fault", "X"), ("cable_pull", 1.0)):
            for _ in range(
                6
            ):  # until the fault lands on power that is on (a loaded machine's own fault may come first)
                d.irradiate(timeout=45)
                time.sleep(0.3)
                t = room.inject(fault, arg)
                measured = room.power_on_at(t)
                if measured:
                    t_off = room.off_after(t)
                    assert t_off is not None, f"{fault}: power stayed on"
                    offs[fault] = (t_off - t) * 1e3
                    if (
                        fault == "contact_loss"
                    ):  # not a latched fault: power stays off while tracking is lost, and the verdict says so
                        d.wait_for(
                            lambda s: {"tracking_not_trusted", "correlation_low"} & set(s["verdict"]),
                            5,
                            f"{fault}: the verdict does not name the loss",
                        )
                    else:
                        d.wait_for(lambda s: s["mode"] == "DISARMED" and s["faults"], 5, f"{fault}: no latched fault")
                time.sleep(1.6)  # the fault's duration
                if measured:
                    break
        assert set(offs) == {"contact_loss", "drive_fault", "cable_pull"}, offs
        assert all(ms < 1200 for ms in offs.values()), offs  # cable pull: 2 frame periods; bench/safety.py measures it

        def on_now() -> float:
            for _ in range(10):
                d.irradiate(timeout=45)
                time.sleep(0.3)
                t = time.monotonic()
                if room.power_on_at(t - 0.01):
                    return t  # on, as the room's module says
            raise AssertionError("power never stayed on long enough to fault the daemon under it")

        # the daemon frozen (SIGSTOP) while irradiating: its guard process turns power off
        # while it is stopped (a write, not the module's host watchdog), and the resumed
        # daemon latches guard_tripped
        t_stop = on_now()
        d.proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        off = room.off_entry_after(t_stop, timeout=0.1)
        d.proc.send_signal(signal.SIGCONT)
        assert off is not None and off["why"] == "write", f"frozen daemon: {off}"
        d.wait_for(lambda s: "guard_tripped" in s["faults"] and not s["power"]["enable"], 10, "no guard_tripped")

        # flooded: every control slot held by an idle connection, and STOP still gets through
        # (again until power was still on when STOP was sent: a loaded machine's own fault may
        # turn it off first, and then this STOP would prove nothing)
        for _ in range(6):
            on_now()
            idle = []
            for _ in range(16):  # control.max_clients
                c = socket.socket(socket.AF_UNIX)
                c.connect(d.sock)
                idle.append(c)
            time.sleep(0.2)
            late = Connection(d.sock, timeout=10)
            t_sent = time.monotonic()
            r = late.call("stop")
            assert r["ok"], r
            was_on = room.power_on_at(t_sent)
            off = room.off_after(t_sent) if was_on else None
            for c in idle:
                c.close()
            late.close()
            if was_on:
                assert off is not None, "STOP behind the flood: power stayed on"
                break
        else:
            raise AssertionError("power was never on when STOP was sent behind the flood")

        # SIGKILL of the daemon while irradiating: its guard turns power off at once (a write;
        # the module's own host watchdog is the layer below)
        on_now()
        t_kill = time.monotonic()
        d.proc.kill()
        d.proc.wait()
        time.sleep(0.5)
        if room.power_on_at(t_kill):
            off = room.off_entry_after(t_kill)
            assert off is not None and (off["t"] - t_kill) < 0.5, "power stayed on after SIGKILL"
            assert off["why"] == "write", f"killed daemon: turned off by {off['why']}, not its guard"
        else:  # the power law or a late frame turned it off in the instant before the kill
            print("SIGKILL: power had gone off on its own just before the kill; the guard's write is not judged")
        assert not room.power_on_at(time.monotonic()), "power on after SIGKILL"
        d.close()

        # restart: DISARMED, power off, whatever the last session was doing
        d = Daemon(room, log)
        s = d.status()
        assert s["mode"] == "DISARMED" and not s["power"]["enable"]
        d.ok("shutdown")
        d.proc.wait(timeout=30)
        assert d.proc.returncode == 0
    finally:
        if d is not None:
            d.close()
        room.stop()

    shift = off_target_check(room, done, SPOTS)
    # what the pyigtl client received: the tracked target and the images' placement, within
    # 0.5 mm of where the room says the tracked tissue was at each snapshot's capture time
    seen = errors_against_truth(igtl_out.read_text().splitlines(), room.truth(), shift)
    print(seen.summary())
    assert seen.snapshots > 30 and len(seen.target) >= 10 and len(seen.placed) >= 20, seen.summary()
    assert np.median(seen.target) < 0.5 and np.median(seen.placed) < 0.5, seen.summary()
    assert np.percentile(seen.target, 90) < 1.0 and np.percentile(seen.placed, 90) < 1.0, seen.summary()

    # the session recording: opens as HDF5, replays as a frame source, plots as the report
    from drivers.imaging.recording import open_recording
    from niuts_daemon.records.session import read_session

    sess = read_session(rec)
    n = len(sess["cycles"]["t"])
    assert n == recorded["cycles"] and sess["planes"] == ["center", "lateral"]
    assert np.nanmax(sess["cycles"]["power_level"]) > 0 and set(sess["cycles"]) >= {
        "servo_error_mm",
        "score_center",
        "q_0",
    }
    assert any(e["event"] == "mode" and e["new"] == "IRRADIATING" for e in sess["events"])
    assert (
        len(sess["frames_dropped"]) + recorded["frames"] == n
    )  # every cycle's frames: written, or recorded as dropped
    replay = open_recording(rec, plane="lateral")
    frames = [img for _, _, img in replay.frames()]
    assert len(frames) == recorded["frames"] and frames[0].shape == (300, 400)
    png = tmp_path / "report.png"
    p = subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "report", rec, "--out", str(png)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["irradiation_s"] > 0 and png.stat().st_size > 20000

    # the treatment records: complete, and the killed session's lines up to the kill
    recs = _records(room)
    assert len(recs) == 2
    first, second = recs
    events = [e["event"] for e in first]
    assert events[0] == "session_start" and "session_end" not in events  # SIGKILL: no end, lines kept
    assert events.count("spot_done") >= 3 and "plan_complete" in events
    assert {e["kind"] for e in first if e["event"] == "fault"} >= {"drive_fault"}
    assert any(e["event"] == "power" and e["enable"] for e in first)
    assert [e["event"] for e in second][-1] == "session_end"
    assert "shutdown by" in second[-1]["why"]


# Patients the tracker was not tuned on (issue 13): another seed, deeper and faster breathing, a
# stone with its acoustic shadow and a rib's shadow beside it.
UNTUNED = {
    "seed7-20mm-stone-rib": {
        "seed": 7,
        "breathing_pp_mm": [20.0, 4.0, 8.0],
        "breathing_period_s": 3.6,
        "stone": True,
        "rib": True,
    },
}


@pytest.mark.parametrize("patient", list(UNTUNED))
def test_a_patient_the_tracker_was_not_tuned_on_is_treated_on_target(tmp_path, patient):
    """Template, track, follow and a plan of three spots on another patient; judged from the
    room's truth: the plan is delivered and nothing is irradiated off target."""
    d_room = tomllib.loads(ROOM_CONFIG.read_text())
    d_room["sim"] |= UNTUNED[patient]
    path = tmp_path / "room.toml"
    path.write_text(tomli_w.dumps(d_room))
    room = Room(tmp_path / "room", config=path)
    d = None
    try:
        d = Daemon(room, tmp_path / "daemon.log")
        done = d.template()
        d.ok("track", on=True)
        d.settle()
        s = d.run_plan(SPOTS)
        assert s["mode"] == "DISARMED" and s["plan"]["done"] == 3 and not s["plan"]["running"]
        d.ok("shutdown")
        d.proc.wait(timeout=30)
    finally:
        if d is not None:
            d.close()
        room.stop()
    shift = off_target_check(room, done, SPOTS)
    # the tissue tracked is the stone itself: the ROIs mark it at rest, where the template's
    # reference frame is (from the room's truth, not the daemon's word; cut at end-inhale it
    # would be up to 20 mm away)
    assert math.dist(shift, [0.0, 0.0, 0.0]) < 3.0, shift
