"""The HIFU output path and its off paths, against the simulated Modbus output module:
read-back, refused arming, write failure, the module's host watchdog (also after SIGKILL of
the process that drives it), the cycle watchdog, and faults seen by the cycle."""

from __future__ import annotations

import asyncio
import contextlib
import json
import subprocess
import sys
import time
import tomllib

import pytest

from drivers.imaging.fault_injection import Injector
from drivers.power.modbus import ModbusPowerOutput
from drivers.power.tripline import TripLine, TripLineSettings
from niuts_daemon.config import ModbusPowerBackend, parse_config
from niuts_daemon.errors import DeviceError
from niuts_daemon.service import Service
from simroom.devices.modbus_module import OutputModule, SimModbusModule
from tests.helpers.run import run_service
from tests.helpers.timing import loaded_machine
from tests.paths import DEFAULT_CONFIG, REPO


@pytest.fixture
async def module():
    sim = await SimModbusModule(OutputModule()).start()
    yield sim
    await sim.stop()


def _backend(port: int, **kw) -> ModbusPowerBackend:
    return ModbusPowerBackend(host="127.0.0.1", port=port, **kw)


def _line(port: int, **kw) -> TripLineSettings:
    return TripLineSettings.of(_backend(port, **kw))


async def _module_and_active_output() -> tuple[SimModbusModule, ModbusPowerOutput]:
    """A simulated module, and the main output connected to it and activated (allowed to energise)."""
    sim = await SimModbusModule(OutputModule()).start()
    main = ModbusPowerOutput(_backend(sim.port))
    await main.connect()
    await main.activate()
    return sim, main


@contextlib.asynccontextmanager
async def _module_output_and_trip_line():
    """A simulated module, the main output on it (active) and a trip line of its own; all closed after."""
    sim, main = await _module_and_active_output()
    line = TripLine(_line(sim.port))
    await asyncio.to_thread(line.connect)
    try:
        yield sim, main, line
    finally:
        await asyncio.to_thread(line.close)
        await main.close()
        await sim.stop()


async def test_connect_sets_the_host_watchdog_and_every_write_is_read_back(module):
    m = module.module
    out = ModbusPowerOutput(_backend(module.port))
    await out.connect()
    try:
        assert out.watchdog_confirmed and m.watchdog == 100
        assert not m.powered
        with pytest.raises(DeviceError):
            await out.set_output(0.5, True)  # not armed (activated) yet
        await out.activate()
        await out.set_output(0.5, True)
        assert m.level == round(0.5 * 32767) and m.enable and out.output == (0.5, True)
        for bad in (1.5, -0.1, float("nan"), float("inf")):
            with pytest.raises(DeviceError, match="calibrated range"):
                await out.set_output(bad, True)
        await out.safe_off()
        assert not m.powered and not m.enable and m.level == 0
    finally:
        await out.close()


async def test_an_unconfirmed_host_watchdog_refuses_to_arm(module):
    out = ModbusPowerOutput(_backend(module.port, watchdog_register=200))  # not in the module's map
    await out.connect()
    try:
        assert not out.watchdog_confirmed
        with pytest.raises(DeviceError, match="host watchdog could not be confirmed: refusing to arm"):
            await out.activate()
    finally:
        await out.close()


async def test_a_read_back_mismatch_faults_and_the_enable_still_goes_off(module):
    m = module.module
    out = ModbusPowerOutput(_backend(module.port))
    await out.connect()
    await out.activate()
    await out.set_output(0.5, True)
    m.stuck_level = m.level  # the analog output stops following its register
    with pytest.raises(DeviceError, match="read-back level"):
        await out.set_output(0.3, True)
    assert out.state.value == "fault"
    await out.safe_off()
    assert not m.enable and not m.powered
    await out.close()


async def test_a_failing_write_faults(module):
    m = module.module
    out = ModbusPowerOutput(_backend(module.port))
    await out.connect()
    await out.activate()
    m.fail_writes = True
    with pytest.raises(DeviceError, match="Modbus exception 4"):
        await out.set_output(0.5, True)
    assert out.state.value == "fault" and not m.powered
    m.fail_writes = False
    await out.close()


async def test_a_lost_link_is_a_device_error_not_a_crash(module):
    """pymodbus raises ConnectionException at the call itself once the link is gone; that
    escaped the guard once and crashed the cycle task (found by bench/safety.py)."""
    out = ModbusPowerOutput(_backend(module.port))
    await out.connect()
    await out.activate()
    out.client.close()  # the cable is pulled: the client is not connected any more
    with pytest.raises(DeviceError, match="write level|write enable|not connected"):
        await out.set_output(0.5, True)
    assert out.state.value == "fault"
    await out.safe_off()  # never raises: it drops the link
    assert out.client is None
    await out.close()


async def test_two_safe_offs_that_fail_together_do_not_raise(module):
    """Found by bench/safety.py under load: the cycle's and a device fault's safe offs failed
    at once; the second found the link already dropped and crashed the cycle."""
    m = module.module
    out = ModbusPowerOutput(_backend(module.port))
    await out.connect()
    await out.activate()
    await out.set_output(0.5, True)
    m.fail_writes = True
    await asyncio.gather(out.safe_off(), out.safe_off(), out.safe_off())
    assert out.client is None and out.state.value == "fault"
    m.fail_writes = False
    await out.close()


def test_the_watchdog_holds_power_off_without_its_link_and_never_feeds_a_module_that_refuses_writes():
    from safety.watchdog import CycleWatchdog

    async def scenario():
        sim = await SimModbusModule(OutputModule()).start()
        m = sim.module
        alive = {"t": time.monotonic()}
        main = {"epoch": 0}  # the main output: not healthy (None), or its count of verified connects
        wd = CycleWatchdog(
            lambda: alive["t"],
            lambda: TripLine(_line(sim.port), name="wd"),
            0.04,
            lambda detail: None,
            settle_s=0.02,
            output_epoch=lambda: main["epoch"],
            retry_s=5.0,
        )
        await asyncio.to_thread(wd.start)
        try:
            assert wd.ready
            m.fail_writes = True
            await asyncio.sleep(0.1)  # no sign of life: it trips, its safe off is refused, its link is dropped
            assert wd.trips and not wd.ready
            requests_before = m.last_request
            for i in range(30):  # the cycle lives again; the main output, not re-made since, then faults
                alive["t"] = time.monotonic()
                await asyncio.sleep(0.01)
                if i == 15:
                    main["epoch"] = None
            assert not wd.ready and m.last_request == requests_before, "the watchdog fed the module"
            m.fail_writes = False
            main["epoch"] = 1  # the main output was reconnected and verified: at once, not at the next retry
            for _ in range(100):
                alive["t"] = time.monotonic()
                await asyncio.sleep(0.01)
                if wd.ready:
                    break
            assert wd.ready
        finally:
            await asyncio.to_thread(wd.stop)
            await sim.stop()

    asyncio.run(scenario())


async def test_modbus_rtu_on_a_pty_read_back_and_host_watchdog():
    """The same module as Modbus RTU on a serial line (a pty null-modem): the driver's own
    serial client, CRC-framed requests, the read-back, and the host watchdog."""
    sim = await SimModbusModule(OutputModule(), rtu=True).start()
    m = sim.module
    out = ModbusPowerOutput(ModbusPowerBackend(transport="rtu", serial_port=sim.rtu_path, timeout_s=0.2))
    try:
        await out.connect()
        assert out.watchdog_confirmed and m.watchdog == 100 and "/dev/pts/" in out.name
        await out.activate()
        await out.set_output(0.25, True)
        assert m.level == round(0.25 * 32767) and m.enable
        t_last = time.monotonic()
        await asyncio.sleep(0.4)  # the host falls silent
        off = [e for e in m.log if e["why"] == "host_watchdog"]
        assert off and not m.powered and off[0]["t"] - t_last < 0.25
    finally:
        await out.close()
        await sim.stop()


def test_rtu_needs_a_serial_port():
    with pytest.raises(ValueError, match="transport = rtu needs serial_port"):
        ModbusPowerBackend(transport="rtu")


def test_a_drivers_fast_off_goes_through_the_watchdogs_own_connection():
    """request_off from another thread (a CAN listener hearing an EMCY): the enable off goes
    out from that thread at once, and the watchdog thread confirms it and books it, with the
    cycle alive."""
    from safety.watchdog import CycleWatchdog

    async def scenario():
        sim, main = await _module_and_active_output()
        m = sim.module
        latched = []
        wd = CycleWatchdog(
            lambda: time.monotonic(),
            lambda: TripLine(_line(sim.port), name="wd"),
            0.04,
            lambda detail: None,
            on_fast_off=latched.append,
        )
        await asyncio.to_thread(wd.start)  # its connect writes the safe state: before power comes on
        try:
            await main.set_output(0.5, True)
            assert m.powered
            t0 = time.monotonic()
            await asyncio.to_thread(wd.request_off, "axis:X: EMCY 0x2310")
            for _ in range(100):
                await asyncio.sleep(0.002)
                if not m.powered:
                    break
            off = [e for e in m.log if e["t"] >= t0 and not (e["enable"] and e["level"] > 0)]
            assert off and off[0]["t"] - t0 < 0.05
            for _ in range(50):  # its read-back done, it books it
                if wd.fast_offs:
                    break
                await asyncio.sleep(0.002)
            assert wd.fast_offs[0][1] == "axis:X: EMCY 0x2310" and latched == ["axis:X: EMCY 0x2310"]
            assert not wd.trips  # the cycle was alive: a fast off, not a watchdog trip
            assert m.level == 0 and not m.enable  # the watchdog's own safe off: the level too
        finally:
            await asyncio.to_thread(wd.stop)
            await main.close()
            await sim.stop()

    asyncio.run(scenario())


async def test_the_host_watchdog_turns_power_off_when_the_host_goes_quiet(module):
    m = module.module
    out = ModbusPowerOutput(_backend(module.port))
    await out.connect()
    await out.activate()
    await out.set_output(0.5, True)
    t_last = time.monotonic()  # ... and then nothing more, as from a hung or dead host
    await asyncio.sleep(0.3)
    off = [e for e in m.log if e["why"] == "host_watchdog"]
    assert off and not m.powered and m.tripped
    # the module times out from the last request it heard (our write's read-back, just before
    # t_last), not from our clock: never early, and within its tick and a loaded loop's delay
    heard = m.last_request
    assert heard <= t_last
    assert 0.1 <= off[0]["t"] - heard < 0.25
    await out.set_output(0.0, False)  # a write takes the outputs back from the watchdog
    assert not m.tripped
    await out.close()


async def test_sigkill_of_the_process_driving_the_output_the_module_turns_power_off(module):
    m = module.module
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "tests.helpers.power_client", str(module.port), cwd=REPO, stdout=asyncio.subprocess.PIPE
    )
    try:
        assert (await asyncio.wait_for(proc.stdout.readline(), 20)).strip() == b"on"
        await asyncio.sleep(0.3)
        assert m.powered
        t_kill = time.monotonic()
        proc.kill()
        await proc.wait()
        for _ in range(100):  # the host watchdog's 100 ms, and the module's own scheduling on a loaded machine
            if not m.powered:
                break
            await asyncio.sleep(0.02)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    off = [e for e in m.log if e["t"] > t_kill and not (e["enable"] and e["level"] > 0)]
    assert off and off[0]["why"] == "host_watchdog" and not m.powered
    # 100 ms timeout + the last write's age when idle (bench/safety.py measures it); here: by the
    # module's own watchdog, and not never
    assert off[0]["t"] - t_kill < 1.0


# -- the daemon with the Modbus output module in its own process -------------------------


@pytest.fixture
def module_proc(tmp_path):
    log = tmp_path / "module.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "simroom.devices.modbus_module", "--log", str(log)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    info = json.loads(proc.stdout.readline())
    yield info["port"], log
    proc.stdin.close()
    proc.wait(timeout=10)


def _module_log(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _cfg(port: int, records=None, **sim):
    d = loaded_machine(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["hifu"]["output"] = {"backend": "modbus", "host": "127.0.0.1", "port": port}
    d["sim"].update(sim)
    if records is not None:
        d["service"]["treatment_records"] = str(records)
    return parse_config(d)


async def _fire(s: Service, timeout: float = 15.0):
    """Arm and fire as the operator would, again after any fault a loaded machine latches on
    the way (a late frame, a warm-up deadline miss), until the output is on."""
    await asyncio.sleep(0.5)
    if s.power.state.value == "inactive":
        await s.power.activate()
    t0 = time.monotonic()
    seen = {}
    while not s.power.output[1]:
        seen.update(s.supervisor.faults)
        last = s.cycle.latest
        assert time.monotonic() - t0 < timeout, (
            f"power never came on: {seen} {s.supervisor.mode} {last.verdict.reasons if last else None} {last.estimate.error_norm if last and last.estimate else None}"
        )
        if s.supervisor.faults:  # only then: acknowledging while IRRADIATING would disarm a fire on its way
            s.supervisor.acknowledge()
        if s.supervisor.mode.value == "DISARMED":
            s.supervisor.arm(time.monotonic())
        if s.supervisor.mode.value == "ARMED":
            s.supervisor.fire(time.monotonic())
        await asyncio.sleep(0.02)


async def test_a_hung_cycle_is_turned_off_by_the_watchdog_thread(module_proc):
    port, log = module_proc
    svc = Service(_cfg(port))
    seen = {}

    async def hang(s: Service):
        await _fire(s)
        seen["t_hang"] = time.monotonic()
        time.sleep(0.5)  # the event loop is blocked: no cycle, no Modbus write from the loop
        seen["faults"] = dict(s.supervisor.faults)

    assert await run_service(svc, 2.5, hang) == 0
    off = [e for e in _module_log(log) if e["t"] > seen["t_hang"] and not (e["enable"] and e["level"] > 0)]
    assert off, "power stayed on"
    # while the loop was still blocked (0.5 s): the watchdog thread's off, not the loop's own
    # (~62 ms + one write when the machine is idle; bench/safety.py measures it)
    assert off[0]["t"] - seen["t_hang"] < 0.5
    assert len(svc.watchdog.trips) >= 1
    await asyncio.sleep(0)
    assert "cycle_silent" in svc.supervisor.faults


async def test_contact_loss_drops_correlation_and_power_goes_off_in_that_cycle(module_proc, tmp_path):
    port, log = module_proc
    cfg = _cfg(port, records=tmp_path / "records")
    outs = []
    svc = Service(cfg, on_outcome=outs.append)
    injectors = []
    for s in svc.sources:
        s.inner = Injector(s.inner)
        injectors.append(s.inner)
    seen = {}

    async def contact_loss(s: Service):
        await _fire(s)
        await asyncio.sleep(0.3)
        # the power law's level follows the breathing (the acting-error cap is zero while the
        # target moves fast): lose contact while the output is on, as read back, or there is no
        # off to time (a loaded machine's CI run lost contact during such a pause)
        t_end = time.monotonic() + 5.0
        while not (s.power.output[1] and s.power.output[0] > 0):
            assert time.monotonic() < t_end, (
                f"power never on to lose: {s.cycle.latest and s.cycle.latest.verdict.reasons}"
            )
            await asyncio.sleep(0.002)
        for j in injectors:
            j.set("noise")  # the anatomy is gone from both planes
        await asyncio.sleep(0.5)
        seen["t_inj"] = min(j.t_first for j in injectors)
        for j in injectors:
            j.set(None)
        await asyncio.sleep(0.5)

    assert await run_service(svc, 8.0, contact_loss) == 0
    t_inj = seen["t_inj"]
    saw = next(o for o in outs if o.t_start >= t_inj)
    assert {"correlation_low", "tracking_not_trusted"} & set(saw.verdict.reasons), saw.verdict.reasons
    off = [e for e in _module_log(log) if e["t"] >= t_inj and not (e["enable"] and e["level"] > 0)]
    assert off and off[0]["t"] <= saw.t_end + 0.002  # written by the cycle that saw the first bad frame
    for o in outs:
        if o.verdict.enable:  # never on without every condition
            assert all(p.trusted for p in o.planes) and o.estimate.error_norm <= cfg.target.limit_mm
    assert not _module_log(log)[-1]["enable"]  # and off after the orderly shutdown
    from niuts_daemon.records.treatment import read

    [path] = (tmp_path / "records").glob("treatment-*.jsonl")
    lines = read(path)
    assert lines[-1]["event"] == "session_end" and lines[-1]["irradiation_s"] > 0
    powered_off = [e for e in lines if e["event"] == "power" and not e["enable"]]
    assert any({"correlation_low", "tracking_not_trusted"} & set(e["reasons"]) for e in powered_off)


def test_the_trip_line_turns_power_off_from_any_thread_with_one_request():
    """A trip is the enable off, sent at once from the calling thread (no event loop); a trip
    while it is in flight sends nothing more; the owner then checks the reply, writes the
    level 0 and reads both back."""

    async def scenario():
        async with _module_output_and_trip_line() as (sim, main, line):
            m = sim.module
            await main.set_output(0.5, True)
            assert m.powered
            t0 = time.monotonic()
            sent = await asyncio.to_thread(lambda: (line.trip("test"), line.trip("again")))
            assert (
                sent == (True, True) and line.trips == 2
            )  # connect's safe off, then "test"; "again" found it in flight
            for _ in range(200):
                if not m.enable:
                    break
                await asyncio.sleep(0.001)
            assert not m.enable and m.level == round(0.5 * 32767)  # the enable alone: that is what turns it off
            off = [e for e in m.log if e["t"] >= t0]
            assert off and off[0]["t"] - t0 < 0.05
            assert await asyncio.to_thread(line.safe_off)
            assert m.level == 0 and not m.enable and line.connected

    asyncio.run(scenario())


def test_the_trip_lines_level_0_is_booked_as_an_off_of_ours():
    """A safe off is the enable off, then the level 0. The level 0 of a confirmation can land
    between the main output's level and its enable, after that safe off's enable off went out
    before the main write began: the main output's read-back then finds level 0 with the
    enable on, no power, and must know it for our off (``t_level0``), not a module that lies
    (a ``power_output`` fault latched at 30 frames/s in the room, 1-2 a minute)."""

    async def scenario():
        async with _module_output_and_trip_line() as (sim, main, line):
            m = sim.module
            await main.set_output(0.5, True)
            n = len(m.log)
            assert await asyncio.to_thread(line.safe_off)
            off = m.log[n:]
            enable_off = next(e["t"] for e in off if not e["enable"])
            level_0 = next(e["t"] for e in off if e["level"] == 0)
            assert enable_off < level_0 and line.t_trip is not None and line.t_level0 is not None
            assert enable_off < line.t_level0 and line.t_trip <= line.t_level0  # each booked once sent, apart

    asyncio.run(scenario())


@pytest.mark.parametrize(
    "answer, why",
    [
        ("coil_on", "enable off: the module has 1, not 0"),  # the FC5 echo, with the coil still on
        ("garbage", "garbage from the module"),  # a frame of an unknown function code
        ("other_tid", "a reply to transaction"),
    ],
)
def test_a_trip_line_whose_module_answers_wrong_is_dropped_with_the_reason(answer, why):
    """A 'module' that answers the enable-off write wrongly: the owner's check names what was
    wrong and drops the line (power is then held off by the interlocks, watchdog_not_ready)."""

    async def scenario():
        async def handle(reader, writer):
            while True:
                try:
                    req = await reader.readexactly(12)
                except asyncio.IncompleteReadError:
                    return
                if answer == "coil_on":
                    writer.write(req[:10] + b"\xff\x00")
                elif answer == "garbage":
                    writer.write(req[:4] + b"\x00\x03\x01\x63\x00")
                else:
                    writer.write(b"\x12\x34" + req[2:])
                await writer.drain()

        from structlog.testing import capture_logs

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        line = TripLine(_line(server.sockets[0].getsockname()[1]))
        try:
            with capture_logs() as logs, pytest.raises(DeviceError, match="safe state could not be written"):
                await asyncio.to_thread(line.connect)
            assert not line.connected and not line.trip("after")
        finally:
            server.close()
            await server.wait_closed()
        return logs

    logs = asyncio.run(scenario())
    failed = [e for e in logs if e["event"] == "tripline_failed"]
    assert failed and why in failed[0]["error"], failed


async def test_one_plane_losing_contact_turns_power_off_through_the_trip_line_before_the_cycle_ends(module_proc):
    """Contact lost under the centre probe only: its frame alone forbids power, so the early
    screen sends the enable off through the trip line as soon as that frame is tracked (the
    module's log shows the enable off with the level still up: the verified level 0 comes
    after), and the reason names the plane."""
    port, log = module_proc
    svc = Service(_cfg(port))
    centre = svc.sources[0]
    centre.inner = Injector(centre.inner)
    seen = {}

    async def loss(s: Service):
        for _ in range(5):  # until the loss lands on power that is on (a loaded machine's late frame may pause it)
            await _fire(s)
            await asyncio.sleep(0.3)
            if not s.power.output[1]:
                continue
            centre.inner.set("noise")
            await asyncio.sleep(0.3)
            seen["t_inj"] = centre.inner.t_first
            seen["fast_offs"] = list(s.watchdog.fast_offs)
            centre.inner.set(None)
            await asyncio.sleep(0.3)
            break
        s.stop_event.set()

    assert await run_service(svc, 30.0, loss) == 0
    assert "t_inj" in seen, "power was never on to lose contact under"
    t_inj = seen["t_inj"]
    after = [e for e in _module_log(log) if e["t"] >= t_inj]
    first_off = next((e for e in after if not (e["enable"] and e["level"] > 0)), None)
    assert first_off is not None, f"power stayed on after the contact loss: {after[:3]}"
    assert not first_off["enable"] and first_off["level"] > 0, after[:3]
    assert any(
        r.startswith("center: ") and ("tracking_not_trusted" in r or "correlation_low" in r)
        for t, r in seen["fast_offs"]
        if t >= t_inj
    ), seen["fast_offs"]


@pytest.mark.parametrize("lies, kept", [(1, True), (10**6, False)])
def test_a_trip_lines_read_back_that_is_not_safe_is_rewritten_for_settle_s_then_dropped(lies, kept):
    """A read-back that is not the safe state may be the cycle's own write landing after the
    trip: the line writes the safe state again and reads back for up to settle_s. A module
    that keeps reading back 'on' (it does not take the writes) drops the line."""

    class Lying(OutputModule):  # the enable reads back on for the first `lies` reads
        def __init__(self):
            super().__init__()
            self.lies = lies

        def get(self, fc, address, count):
            if fc == 1 and self.lies > 0:
                self.lies -= 1
                return [True]
            return super().get(fc, address, count)

    async def scenario():
        from structlog.testing import capture_logs

        sim = await SimModbusModule(Lying()).start()
        line = TripLine(_line(sim.port), settle_s=0.03)
        try:
            with capture_logs() as logs:
                try:
                    await asyncio.to_thread(line.connect)
                except DeviceError:
                    pass
            return line.connected, [e["event"] for e in logs]
        finally:
            await asyncio.to_thread(line.close)
            await sim.stop()

    connected, events = asyncio.run(scenario())
    assert connected == kept
    assert "tripline_rewrite" in events
    assert ("tripline_dropped" in events) != kept
