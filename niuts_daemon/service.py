"""The controller service: device lifecycle, the cycle task, the summary line, shutdown.

Start-up connects every device (INACTIVE: readable, nothing moves or energises), writes the
safe state to the power output, and comes up DISARMED. SIGTERM / SIGINT / the end of
``duration``: power off first, then stop motion, then close devices, exit 0. An unhandled
exception in any task: power off, log it, exit non-zero.
"""

from __future__ import annotations

import asyncio
import functools
import gc
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from drivers.base import Device, DeviceState, FocusDriver, FrameSource, MotorAxis, PowerOutput
from niuts_daemon import devices, logs, sdnotify
from niuts_daemon.config import Config
from niuts_daemon.cycle import Controls, Cycle, CycleOutcome
from niuts_daemon.errors import NiutsError
from niuts_daemon.operator.readback import power_row, power_status
from niuts_daemon.robot import kinematics
from niuts_daemon.rt import in_thread
from niuts_daemon.stats import summarize
from safety.supervisor import Supervisor
from safety.watchdog import CycleWatchdog

if TYPE_CHECKING:  # imported where used: h5py and the record's files only when asked for
    from niuts_daemon.guard_link import GuardLink
    from niuts_daemon.live import LiveViews
    from niuts_daemon.operator.server import ControlServer
    from niuts_daemon.records.session import SessionRecorder
    from niuts_daemon.records.treatment import TreatmentRecord

log = structlog.get_logger("service")

SHUTDOWN_STEP_TIMEOUT_S = 2.0
#: the signals that stop the service in order (power off first): systemd's, a terminal's, a hang-up
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class Service:
    """One controller daemon over the devices its configuration names."""

    def __init__(self, cfg: Config, on_outcome: Callable[[CycleOutcome], None] | None = None, control: bool = False):
        from niuts_daemon.calibration.chain import guard_for

        cfg, self.chain_guard = guard_for(cfg)  # the measured chain, when configured, replaces the typed-in one
        self.cfg = cfg
        self.control_enabled = control  # the operator's control socket (``niuts run`` opens it)
        self.control: ControlServer | None = None
        self.live: LiveViews | None = None  # the operator's live views (Slicer, browser), when configured
        self.ctx = devices.device_context(cfg)
        self.kin = kinematics.build(cfg.robot)
        self.supervisor = Supervisor(fire_by_other_operator=cfg.control.fire_by_other_operator)
        self.controls = Controls()
        self._on_outcome = on_outcome
        self._window: list[CycleOutcome] = []
        built = devices.build(cfg, self.ctx, self.kin.joint_names)
        self.sources: list[FrameSource] = built.sources
        self.axes: list[MotorAxis] = built.axes
        self.power: PowerOutput = built.power
        self.focus: FocusDriver = built.focus
        self._loop: asyncio.AbstractEventLoop | None = None  # the service's loop, once started
        self.watchdog = self._make_watchdog()  # its thread starts with the service
        # an enable read back off after its trip line's enable off is that off; a level 0 after its level 0
        if hasattr(self.power, "off_elsewhere_t") and hasattr(self.power, "level0_elsewhere_t"):
            wd = self.watchdog
            self.power.off_elsewhere_t = lambda: wd.last_trip_t
            self.power.level0_elsewhere_t = lambda: wd.last_level0_t
        self.cycle = Cycle(
            cfg,
            self.sources,
            self.axes,
            self.power,
            self.kin,
            self.supervisor,
            self.controls,
            self._outcome,
            watchdog=self.watchdog,
            focus=self.focus,
            on_power=self._power_written,
            cycle_hooks=self.ctx.cycle_hooks,
            alive_hooks=self.ctx.alive_hooks,
        )
        self.stop_event = asyncio.Event()
        self.treatment_record: TreatmentRecord | None = None  # the treatment's audit record (JSON lines)
        self.session_recorder: SessionRecorder | None = None  # the session recording (HDF5), while on
        self.guard: GuardLink | None = None  # the guard process's link, once spawned (a Modbus TCP output)
        self.stop_reason = "shutdown"
        from niuts_daemon.operations import Operations

        self.ops = Operations(cfg, self.supervisor, self.controls, self)

    @property
    def devices(self) -> list[Device]:
        """Every device, the power output first (it is connected first and turned off first)."""
        return [self.power, *self.axes, self.focus, *self.sources]

    def _outcome(self, out: CycleOutcome) -> None:
        if not out.deadline_met:  # which stage overran (or whether the cycle was only descheduled)
            log.warning(
                "late_cycle",
                seq=out.seq,
                cycle_ms=round(out.cycle_ms, 3),
                stage_ms={k: round(v, 3) for k, v in out.stage_ms.items()},
                stage_cpu_ms={k: round(v, 3) for k, v in out.stage_cpu_ms.items()},
            )
        if self.live is not None:  # first: before the plan may move its aim on to the next spot
            self.live.publish(out)
        self._window.append(out)
        self.ops.on_outcome(out)
        if self.session_recorder is not None:
            try:
                self.session_recorder.add(out, self.supervisor.mode.value, power_row(self.power))
            except Exception as exc:  # the recording stops; the treatment does not
                log.error("recording_failed", error=repr(exc))
                rec, self.session_recorder = self.session_recorder, None
                rec.error = repr(exc)
                in_thread("recording-close", rec.close)  # its thread and writer end, the file is closed
        if self._on_outcome is not None:
            self._on_outcome(out)

    async def start(self) -> None:
        """Connect and verify every device; come up DISARMED with power off."""
        self._loop = asyncio.get_running_loop()
        loop = self._loop

        def log_failed(why: str) -> None:  # from whichever thread logged
            try:
                loop.call_soon_threadsafe(self._record_failed, why)
            except RuntimeError:
                pass  # the loop is closed: the service is gone

        logs.on_failure = log_failed
        async with asyncio.timeout(self.cfg.service.startup_timeout_s):
            await self.power.connect()  # first: so that power is known off before anything else
            await self.power.safe_off()
            for dev in self.devices[1:]:
                await dev.connect()
        if self.cfg.service.treatment_records:
            from niuts_daemon.calibration.chain import record_fields
            from niuts_daemon.records.treatment import TreatmentRecord

            self.treatment_record = TreatmentRecord(self.cfg.service.treatment_records, on_failure=self._record_failed)
            self.treatment_record.write("calibration", **record_fields(self.chain_guard))
            self.supervisor.record = self.treatment_record
        self._start_watchdog()
        from niuts_daemon import rt

        self.rt_threads = rt.raise_threads()  # the watchdog and CAN listener above the loop, not below it
        rt.short_switch_interval()  # and they get the interpreter lock within 1 ms when they need it
        rt.opencv_on_the_loop_thread()
        await self._start_guard()
        for dev in (*self.axes, self.focus):  # a drive or focus-link fault turns power off now, not at the next frame
            dev.set_fault_handler(self._device_fault)
        self.cycle.warm_up()
        for s in self.sources:
            await s.activate()
        await self.focus.activate()
        self.controls.tracking = self.cfg.service.auto_track
        self.controls.planned_level = self.cfg.hifu.planned_level
        if self.cfg.service.auto_follow:
            for a in self.axes:
                await a.activate()
            self.controls.following = True
        if self.control_enabled:
            from niuts_daemon.operator.server import ControlServer

            self.control = ControlServer(self, self.cfg.control)
            await self.control.start()
        from niuts_daemon.live import LiveViews

        if LiveViews.wanted(self.cfg):
            self.live = LiveViews(self)
            self.live.start()
        # start-up made many long-lived objects: move them out of the collector's way, so that
        # full collections stay short and never stall the cycle (measured: 50+ ms otherwise)
        gc.collect()
        gc.freeze()
        sdnotify.notify("READY=1")  # only now: every device is connected and verified
        log.info(
            "ready",
            mode=self.supervisor.mode.value,
            planes=[p.name for p in self.cfg.imaging.planes],
            joints=list(self.kin.joint_names),
            following=self.controls.following,
        )

    def _record_failed(self, why: str) -> None:
        """The treatment record or the log cannot be written: latch ``record_failed`` and turn
        power off (the trip line first); never raises."""
        try:
            if self.watchdog is not None:
                self.watchdog.off_now("record_failed")
            self.supervisor.record_failed(why)
            asyncio.get_running_loop().create_task(self.power.safe_off(), name="power off (record failed)")
        except Exception:
            pass  # the trip line and the fault are what matter; the verified write follows in the cycle

    def _device_fault(self, dev: Device, reason: str) -> None:
        """A device reported a fault between cycles: latch it and turn power off at once."""
        self.supervisor.fault("focus_fault" if dev is self.focus else "drive_fault", f"{dev.name}: {reason}")
        self.watchdog.off_now(f"{dev.name}: {reason}")  # the trip line, now; the verified write follows
        asyncio.get_running_loop().create_task(self.power.safe_off(), name="power off (device fault)")

    def _make_watchdog(self) -> CycleWatchdog:
        """The cycle watchdog, to run in its own thread with its own connection to the power
        output (the trip line, for a Modbus TCP unit; the simulated room's output has one link,
        so there it asks the main loop to write the safe state). Started by :meth:`start`."""
        out = self.cfg.hifu.output
        make = None
        if out.backend == "modbus" and out.transport == "tcp":
            from drivers.power.tripline import TripLine, TripLineSettings

            make = functools.partial(
                TripLine,
                TripLineSettings.of(out),
                name="power:watchdog",
                settle_s=self.cfg.hifu.write_timeout_ms / 1000.0 + 0.01,
            )
        # Modbus RTU: one serial line has one master, so the watchdog thread cannot hold a
        # connection of its own; it asks the main loop (as for the simulated room's output),
        # and a hung loop is left to the module's host watchdog.

        def in_loop(fn: Callable[[], None]) -> None:  # from the watchdog's thread
            assert self._loop is not None, "the watchdog runs only once the service has started"
            self._loop.call_soon_threadsafe(fn)

        def trip(detail: str) -> None:
            def latch() -> None:
                self.supervisor.fault("cycle_silent", detail)
                if make is None:
                    asyncio.ensure_future(self.power.safe_off())

            in_loop(latch)

        def last() -> float | None:
            return self.cycle.alive_t

        def main_output_epoch() -> int | None:  # read from the watchdog's thread: one attribute each
            healthy = self.power.state in (DeviceState.INACTIVE, DeviceState.ACTIVE) and self.power.link_up
            return self.power.connects if healthy else None

        def fast_off(reason: str) -> None:  # from the watchdog's thread: latch it in the loop as well
            def latch() -> None:
                self.supervisor.fault("drive_fault", reason)
                wd.offs_latched += 1  # the cycle's power writes may go on again (the fault holds power off)

            in_loop(latch)

        wd = CycleWatchdog(
            last,
            make,
            self.cfg.service.watchdog_ms / 1000.0,
            trip,
            settle_s=self.cfg.hifu.write_timeout_ms / 1000.0 + 0.01,
            output_epoch=main_output_epoch,
            on_fast_off=fast_off,
        )
        return wd

    def _start_watchdog(self) -> None:
        """Start the cycle watchdog's thread and give it the drivers' own fast off paths."""
        self.watchdog.start()
        for dev in self.axes:  # a driver that hears of a fault in its own thread turns power off through the watchdog
            dev.set_fast_off(self.watchdog.request_off)
            dev.set_late_policy(self.cycle.tolerate_late)  # a late reply: service.late_tolerance, as a late cycle
            self.watchdog.checks.append(dev.heartbeat_overdue)

    def _power_written(self, level: float, enable: bool, reasons: tuple[str, ...]) -> None:
        """Every power write, into the treatment record (when one is kept)."""
        if self.treatment_record is not None:
            self.treatment_record.power(level, enable, reasons)

    async def _start_guard(self) -> None:
        """The guard process, before the cycle starts: fed by the cycle watchdog thread while the
        cycle is alive; power may be on, and arming may happen, only while it reports ready."""
        out = self.cfg.hifu.output
        if not self.cfg.guard.enabled or out.backend != "modbus" or out.transport != "tcp":
            return  # it needs a connection of its own: Modbus TCP only (RTU has one master)
        from niuts_daemon.guard_link import GuardLink

        loop = asyncio.get_running_loop()

        def tripped(why: str) -> None:  # on the loop: latched, so that power stays off until acknowledged
            self.supervisor.fault("guard_tripped", why)
            loop.create_task(self.power.safe_off(), name="power off (guard tripped)")

        self.guard = GuardLink(
            out,
            self.cfg.guard,
            lambda: self.cycle.alive_t,
            self.cfg.service.watchdog_ms / 1000.0,
            tripped,
            settle_s=self.cfg.hifu.write_timeout_ms / 1000.0 + 0.01,
        )
        await self.guard.start()
        self.cycle.attach_guard(self.guard)
        self.watchdog.checks.append(self.guard.feed)

    async def set_recording(self, on: bool) -> dict:
        """Start or stop the session recording (HDF5, written off the cycle)."""
        if on:
            if self.session_recorder is not None:
                return {"recording": self.session_recorder.status()}
            from niuts_daemon.records.session import SessionRecorder

            rc = self.cfg.recording
            path = Path(rc.directory) / f"session-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}.h5"
            self.session_recorder = await asyncio.to_thread(
                SessionRecorder, path, self.cfg, rc.queue_frames, rc.frames_every
            )
            self.supervisor.on_event = self.session_recorder.event
            from niuts_daemon.calibration.chain import record_fields

            self.session_recorder.event(
                "calibration", **record_fields(self.chain_guard)
            )  # the chain's hash in the recording
            log.warning("recording_started", file=str(path))
            return {"recording": self.session_recorder.status()}
        rec, self.session_recorder = self.session_recorder, None
        if rec is None:
            return {"recording": None}
        self.supervisor.on_event = None
        st = await asyncio.to_thread(rec.close)
        log.warning("recording_stopped", **st)
        return {"recording": st}

    async def shutdown(self) -> None:
        """Power off first, then stop motion, then close every device. Never raises."""
        self.off_first("shutdown")
        await _bounded(self.power.safe_off(), "power_off")
        if self.control is not None:
            await _bounded(self.control.close(), "close control socket")
            self.control = None
        if self.session_recorder is not None:
            await _bounded(self.set_recording(False), "close recording", timeout=30.0)
        if self.live is not None:
            self.live.close()
            self.live = None
        self.watchdog.stop()  # joins its thread: it polls every 2 ms, its close is one bounded write
        if self.guard is not None:
            await _bounded(self.guard.close(), "close guard", timeout=4.0)
        sdnotify.notify("STOPPING=1")
        self.supervisor.stop(who="service", reason="shutdown")
        self.controls.following = False
        for a in self.axes:
            await _bounded(a.deactivate(), f"stop {a.name}")
        for dev in self.devices:
            await _bounded(dev.close(), f"close {dev.name}")
        if self.treatment_record is not None:
            self.treatment_record.close(self.stop_reason)
            self.treatment_record = None
        if logs.on_failure is not None:
            logs.on_failure = None
        await _bounded(self.ctx.close(), "close simulated room", timeout=4.0)

    async def _summary_loop(self) -> None:
        every = self.cfg.service.summary_interval_s
        while True:
            await asyncio.sleep(every)
            window, self._window = self._window, []
            log.info("summary", **self.summary(window))

    async def _watchdog_ping_loop(self) -> None:
        """Ping systemd's watchdog only while the cycle is healthy: a recent cycle that met
        its deadline. A hung or dead cycle stops the pings and systemd restarts the service."""
        period = self.cfg.service.frame_period_s
        while True:
            await asyncio.sleep(0.25)
            last = self.cycle.latest
            if (
                last is not None
                and time.monotonic() - last.t_end < 2 * period + self.cycle.budget
                and last.deadline_met
            ):
                sdnotify.notify("WATCHDOG=1")

    def summary(self, window: list[CycleOutcome]) -> dict:
        """The once-a-second status line: frames, tracking, correlation, servo error, power, timing."""
        last = window[-1] if window else self.cycle.latest
        cyc = summarize(o.cycle_ms for o in window)
        d: dict = {
            "frames": len(window),
            "mode": self.supervisor.mode.value,
            "faults": sorted(self.supervisor.faults),
            "cycle_p99_ms": round(cyc["p99"], 3) if window else None,
            "cycle_max_ms": round(cyc["max"], 3) if window else None,
            "deadline_misses": self.cycle.counters.deadline_misses,
            "dropped_frames": sum(s.dropped for s in self.sources),
            "power": power_status(self.power)["level"],  # read back; None: unknown
        }
        if last is not None:
            for p, tr in zip(self.cfg.imaging.planes, last.planes, strict=False):
                d[f"{p.name}_state"] = tr.state
                d[f"{p.name}_corr"] = round(tr.score, 3) if np.isfinite(tr.score) else None
            e = last.estimate.error_norm if last.estimate else None
            d["servo_error_mm"] = round(e, 3) if e is not None else None
            if last.true_error_mm is not None:
                d["true_error_mm"] = round(last.true_error_mm, 3)
            d["speed_limited"] = any(o.speed_limited for o in window)
        return d

    async def run(self, duration: float | None = None, handle_signals: bool = False) -> int:
        """Run until stopped (signal, ``stop_event``, or ``duration`` seconds). Returns the exit code."""
        loop = asyncio.get_running_loop()
        if handle_signals:
            for sig in STOP_SIGNALS:
                loop.add_signal_handler(sig, self._signal, sig)
        rc = 0
        tasks: list[asyncio.Task] = []
        try:
            try:
                await self.start()
            except (NiutsError, OSError, TimeoutError) as exc:
                log.error("startup_failed", error=str(exc) or type(exc).__name__)
                rc = 1
                return rc
            t_end = None if duration is None else time.monotonic() + duration
            tasks = [
                asyncio.create_task(self.cycle.run(self.stop_event), name="cycle"),
                asyncio.create_task(self._summary_loop(), name="summary"),
            ]
            if "WATCHDOG_USEC" in os.environ:
                tasks.append(asyncio.create_task(self._watchdog_ping_loop(), name="sd-watchdog"))
            stopper = asyncio.create_task(self.stop_event.wait(), name="stop")
            tasks.append(stopper)
            timeout = None if t_end is None else max(0.0, t_end - time.monotonic())
            done, _ = await asyncio.wait(tasks, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t is not stopper and not t.cancelled() and t.exception() is not None:
                    crash = t.exception()
                    await _bounded(self.power.safe_off(), "power_off")  # off first, then talk
                    log.critical("task_crashed", task=t.get_name(), error=repr(crash), exc_info=crash)
                    self.stop_reason = f"crash in {t.get_name()}: {crash!r}"
                    rc = 1
            if not done:
                log.info("duration_elapsed", seconds=duration)
        finally:
            self.stop_event.set()  # the cycle also stops by itself, should a cancel get lost
            for t in tasks:
                t.cancel()
            if tasks:
                _, stuck = await asyncio.wait(tasks, timeout=SHUTDOWN_STEP_TIMEOUT_S)
                for t in stuck:
                    log.error("task_did_not_stop", task=t.get_name())
                    rc = rc or 1
            await self.shutdown()
            if handle_signals:
                for sig in STOP_SIGNALS:
                    loop.remove_signal_handler(sig)
            c = self.cycle.counters
            log.info(
                "stopped",
                rc=rc,
                cycles=c.cycles,
                deadline_misses=c.deadline_misses,
                stale_waits=c.stale,
                faults=c.faults,
            )
        return rc

    # -- what the operator's commands ask of the service (operations.RunningService) --------
    def latest_outcome(self) -> CycleOutcome | None:
        """The last cycle's outcome (None before the first)."""
        return self.cycle.latest

    def cycle_counters(self) -> dict[str, int]:
        """The cycle's running counts."""
        return dict(vars(self.cycle.counters))

    def power_output(self) -> tuple[float, bool]:
        """The level and enable the HIFU output last confirmed."""
        return self.power.output

    def power_status(self) -> dict[str, Any]:
        """The HIFU output as the module last reported it, with its age; or unknown (for status)."""
        return power_status(self.power)

    def device_report(self) -> list[dict]:
        """Every device: its name, lifecycle state and fault reason."""
        return [{"name": dev.name, "state": dev.state.value, "reason": dev.fault_reason} for dev in self.devices]

    def calibration_refusals(self) -> list[str]:
        """Why the measured calibration chain forbids arming (none when it allows it or none is configured)."""
        return self.chain_guard.refusals() if self.chain_guard is not None else []

    def off_path_ready(self) -> bool:
        """The cycle watchdog runs and holds its own way to turn the output off."""
        return self.watchdog.ready

    def recording_status(self) -> dict | None:
        """The session recording's status, None when not recording."""
        return self.session_recorder.status() if self.session_recorder is not None else None

    def audit(self, event: str, **values) -> None:
        """An event into the treatment record, when one is kept."""
        if self.treatment_record is not None:
            self.treatment_record.write(event, **values)

    def power_off_soon(self, why: str) -> None:
        """The safe state on the output, scheduled now (ahead of anything queued)."""
        asyncio.get_running_loop().create_task(self.power.safe_off(), name=f"power off ({why})")

    async def activate_power_output(self) -> DeviceState | None:
        """INACTIVE -> ACTIVE for the HIFU output; the state it is stuck in otherwise, else None."""
        if self.power.state is DeviceState.INACTIVE:
            await self.power.activate()  # refuses when the module's host watchdog is unconfirmed
        elif self.power.state is not DeviceState.ACTIVE:
            return self.power.state
        return None

    async def activate_axes(self) -> tuple[str, DeviceState] | None:
        """Enable every INACTIVE drive; (name, state) of the first that cannot be, else None."""
        for a in self.axes:
            if a.state is DeviceState.INACTIVE:
                await a.activate()
            elif a.state is not DeviceState.ACTIVE:
                return a.name, a.state
        return None

    async def reset_faulted_devices(self) -> list[str]:
        """Reset each faulted device (drives are enabled again while following); "name: why"
        for each that could not be."""
        problems = []
        for dev in self.devices:
            faulted = dev.state is DeviceState.FAULT or (dev is self.power and not self.power.link_up)
            if not faulted:
                continue
            try:
                await dev.reset_fault()
                if dev in self.axes and self.controls.following and dev.state is DeviceState.INACTIVE:
                    await dev.activate()
            except Exception as exc:
                problems.append(f"{dev.name}: {exc}")
        return problems

    def restart_servo(self, keep_moves: bool = False) -> None:
        """The servo restarts from the measured position at the next cycle (``keep_moves``: see
        :meth:`Cycle.restart_servo`)."""
        self.cycle.restart_servo(keep_moves)

    @property
    def template_kind(self) -> str:
        """What the planes are tracked with ("robust" or "first frame")."""
        return self.cycle.template_kind

    def use_templates(self, tpls) -> None:
        """Track with these robust templates from the next cycle on."""
        self.cycle.use_templates(tpls)

    def off_first(self, why: str) -> None:
        """Power off through the trip line now (one non-blocking send), before anything else:
        the first step of STOP, a stop signal and shutdown. Never raises."""
        try:
            if self.watchdog is not None:
                self.watchdog.off_now(why)
        except Exception:
            pass  # the verified write that follows is the off path then

    def guard_ready(self) -> bool | None:
        """The guard process reports ready; None when none is configured (a simulated output)."""
        return self.guard.ready if self.guard is not None else None

    def guard_state(self) -> str | None:
        """The guard process's state for status; None when none is configured."""
        return self.guard.state if self.guard is not None else None

    def _signal(self, sig: signal.Signals) -> None:
        """Orderly stop (SIGTERM, SIGINT, SIGHUP): power off through the trip line first, then
        disarm, then the verified write and the record, then let the cycle end. Never raises."""
        self.off_first(f"signal {sig.name}")
        self.stop_event.set()
        self.stop_reason = f"signal {sig.name}"
        try:
            self.supervisor.stop(who="service", reason=f"signal {sig.name}")
            asyncio.get_running_loop().create_task(
                _bounded(self.power.safe_off(), "power_off"), name="power off (signal)"
            )
            log.warning("signal", signal=sig.name)
        except Exception:
            pass


async def _bounded(aw, what: str, timeout: float = SHUTDOWN_STEP_TIMEOUT_S) -> None:
    """Await a shutdown step, shielded from cancellation and bounded in time; log failures."""
    try:
        async with asyncio.timeout(timeout):
            await asyncio.shield(aw)
    except Exception as exc:
        log.error("shutdown_step_failed", step=what, error=repr(exc))


__all__ = ["Service", "DeviceState"]
