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

import numpy as np
import structlog

from drivers import registry
from drivers.base import DeviceState
from drivers.imaging.health import MonitoredSource
from niuts_daemon import logs, sdnotify
from niuts_daemon.config import Config
from niuts_daemon.cycle import Controls, Cycle, CycleOutcome
from niuts_daemon.errors import NiutsError
from niuts_daemon.robot import kinematics
from niuts_daemon.stats import summarize
from safety.supervisor import Supervisor

log = structlog.get_logger("service")

SHUTDOWN_STEP_TIMEOUT_S = 2.0
#: the signals that stop the service in order (power off first): systemd's, a terminal's, a hang-up
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class Service:
    """One controller daemon over the devices its configuration names."""

    def __init__(self, cfg: Config, on_outcome: Callable[[CycleOutcome], None] | None = None, control: bool = False):
        self.cfg = cfg
        self.control_enabled = control  # the operator's control socket (``niuts run`` opens it)
        self.control = None
        self.recorder = None
        self.ctx = registry.DeviceContext(cfg)
        self.kin = kinematics.build(cfg.robot)
        self.supervisor = Supervisor(fire_by_other_operator=cfg.control.fire_by_other_operator)
        self.controls = Controls()
        self._on_outcome = on_outcome
        self._window: list[CycleOutcome] = []
        self.sources = [
            MonitoredSource(registry.create("frames", p.source.backend, self.ctx, plane=p, index=i))
            for i, p in enumerate(cfg.imaging.planes)
        ]
        by_joint = {a.joint: a for a in cfg.motion.axes}
        self.axes = [
            registry.create("axis", by_joint[j].drive.backend, self.ctx, axis=by_joint[j]) for j in self.kin.joint_names
        ]
        self.power = registry.create("power", cfg.hifu.output.backend, self.ctx, hifu=cfg.hifu)
        self.focus = registry.create("focus", cfg.focus.driver.backend, self.ctx)
        self.cycle = Cycle(
            cfg, self.sources, self.axes, self.power, self.kin, self.supervisor, self.controls, self._outcome
        )
        self.cycle.cycle_hooks = self.ctx.cycle_hooks
        self.cycle.alive_hooks = self.ctx.alive_hooks
        self.stop_event = asyncio.Event()
        self.watchdog = None
        self.guard = None  # the guard process's link (niuts_daemon/guard_link.py), with a Modbus TCP output
        self.record = None
        self.stop_reason = "shutdown"
        from niuts_daemon.operations import Operations

        self.ops = Operations(self)

    @property
    def devices(self) -> list:
        return [self.power, *self.axes, self.focus, *self.sources]

    def _outcome(self, out: CycleOutcome) -> None:
        self._window.append(out)
        self.ops.on_outcome(out)
        if self.recorder is not None:
            try:
                self.recorder.add(out, self.supervisor.mode.value, self.power.output)
            except Exception as exc:  # the recording stops; the treatment does not
                log.error("recording_failed", error=repr(exc))
                self.recorder.error = repr(exc)
                self.recorder = None
        if self._on_outcome is not None:
            self._on_outcome(out)

    async def start(self) -> None:
        """Connect and verify every device; come up DISARMED with power off."""
        loop = asyncio.get_running_loop()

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
            from niuts_daemon.records.treatment import TreatmentRecord

            self.record = TreatmentRecord(self.cfg.service.treatment_records, on_failure=self._record_failed)
            self.supervisor.record = self.cycle.record = self.record
        self._start_watchdog()
        from niuts_daemon import rt

        self.rt_threads = rt.raise_threads()  # the watchdog and CAN listener above the loop, not below it
        await self._start_guard()
        for dev in (*self.axes, self.focus):  # a drive or focus-link fault turns power off now, not at the next frame
            dev.on_fault = self._device_fault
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

    def _device_fault(self, dev, reason: str) -> None:
        """A device reported a fault between cycles: latch it and turn power off at once."""
        self.supervisor.fault("focus_fault" if dev is self.focus else "drive_fault", f"{dev.name}: {reason}")
        if self.watchdog is not None:
            self.watchdog.off_now(f"{dev.name}: {reason}")  # the trip line, now; the verified write follows
        asyncio.get_running_loop().create_task(self.power.safe_off(), name="power off (device fault)")

    def _start_watchdog(self) -> None:
        """The cycle watchdog, in its own thread with its own connection to the power output
        (the trip line, for a Modbus TCP unit; the simulated room's output has one link, so
        there it asks the main loop to write the safe state)."""
        from safety.watchdog import CycleWatchdog

        loop = asyncio.get_running_loop()
        out = self.cfg.hifu.output
        make = None
        if out.backend == "modbus" and out.transport == "tcp":
            from drivers.power.tripline import TripLine

            make = functools.partial(
                TripLine, out, name="power:watchdog", settle_s=self.cfg.hifu.write_timeout_ms / 1000.0 + 0.01
            )
        # Modbus RTU: one serial line has one master, so the watchdog thread cannot hold a
        # connection of its own; it asks the main loop (as for the simulated room's output),
        # and a hung loop is left to the module's host watchdog.

        def trip(detail: str) -> None:
            def in_loop():
                self.supervisor.fault("cycle_silent", detail)
                if make is None:
                    asyncio.ensure_future(self.power.safe_off())

            loop.call_soon_threadsafe(in_loop)

        def last() -> float | None:
            return self.cycle.alive_t

        def main_output_epoch() -> int | None:  # read from the watchdog's thread: one attribute each
            healthy = (
                self.power.state in (DeviceState.INACTIVE, DeviceState.ACTIVE)
                and getattr(self.power, "client", True) is not None
            )
            return getattr(self.power, "connects", 0) if healthy else None

        def fast_off(reason: str) -> None:  # from the watchdog's thread: latch it in the loop as well
            def latch():
                self.supervisor.fault("drive_fault", reason)
                self.watchdog.offs_latched += 1  # the cycle's power writes may go on again (the fault holds power off)

            loop.call_soon_threadsafe(latch)

        self.watchdog = CycleWatchdog(
            last,
            make,
            self.cfg.service.watchdog_ms / 1000.0,
            trip,
            settle_s=self.cfg.hifu.write_timeout_ms / 1000.0 + 0.01,
            output_epoch=main_output_epoch,
            on_fast_off=fast_off,
        )
        self.watchdog.start()
        self.cycle.watchdog_tripped = self.watchdog.tripped
        self.cycle.watchdog = self.watchdog
        self.cycle.focus = self.focus
        for dev in self.axes:  # a driver that hears of a fault in its own thread turns power off through the watchdog
            dev.fast_off = self.watchdog.request_off
            if hasattr(dev, "heartbeat_overdue"):
                self.watchdog.checks.append(dev.heartbeat_overdue)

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
        self.cycle.guard = self.guard
        self.watchdog.checks.append(self.guard.feed)

    async def set_recording(self, on: bool) -> dict:
        """Start or stop the session recording (HDF5, written off the cycle)."""
        if on:
            if self.recorder is not None:
                return {"recording": self.recorder.status()}
            from niuts_daemon.records.session import SessionRecorder

            rc = self.cfg.recording
            path = Path(rc.directory) / f"session-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}.h5"
            self.recorder = await asyncio.to_thread(SessionRecorder, path, self.cfg, rc.queue_frames, rc.frames_every)
            self.supervisor.on_event = self.recorder.event
            log.warning("recording_started", file=str(path))
            return {"recording": self.recorder.status()}
        rec, self.recorder = self.recorder, None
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
        if self.recorder is not None:
            await _bounded(self.set_recording(False), "close recording", timeout=30.0)
        if self.watchdog is not None:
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
        if self.record is not None:
            self.record.close(self.stop_reason)  # never raises: a failed write is counted, not thrown
            self.record = None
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
            "power": self.power.output[0],
        }
        if last is not None:
            for p, tr in zip(self.cfg.imaging.planes, last.planes):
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
                    exc = t.exception()
                    await _bounded(self.power.safe_off(), "power_off")  # off first, then talk
                    log.critical("task_crashed", task=t.get_name(), error=repr(exc), exc_info=exc)
                    self.stop_reason = f"crash in {t.get_name()}: {exc!r}"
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

    def off_first(self, why: str) -> None:
        """Power off through the trip line now (one non-blocking send), before anything else:
        the first step of STOP, a stop signal and shutdown. Never raises."""
        try:
            if self.watchdog is not None:
                self.watchdog.off_now(why)
        except Exception:
            pass  # the verified write that follows is the off path then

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
