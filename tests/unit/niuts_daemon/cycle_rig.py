"""A cycle over in-memory fakes (drivers.fakes), for the cycle's and the operations' unit tests.

Every plane sees the same speckle image every frame, so a first-frame template matches at
its own place with correlation 1 and the target sits on the focus (the default ROI is centred
on the focus's pixel): with the operator's consent and every device healthy, power may be on.
"""

from __future__ import annotations

import asyncio
import time
import tomllib
from typing import Any

import numpy as np

from drivers.base import DeviceState
from drivers.fakes import FakeAxis, FakeFocus, FakeFrameSource, FakeOffLine, FakePowerOutput
from niuts_daemon.config import Config, parse_config
from niuts_daemon.cycle import Controls, Cycle, CycleOutcome
from niuts_daemon.operations import Operations, RunningService
from niuts_daemon.operator.readback import power_status
from niuts_daemon.robot import kinematics
from safety.supervisor import Supervisor
from safety.watchdog import CycleWatchdog
from tests.paths import DEFAULT_CONFIG


def config(**service: Any) -> Config:
    """The default configuration with these [service] keys replaced: by default 5 frames/s
    (stale after 400 ms) and a 100 ms budget, since these tests are about decisions and a
    shared machine may deschedule the test process for tens of milliseconds."""
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["service"].update({"frame_rate_hz": 5.0, "cycle_budget_ms": 100.0, "watchdog_ms": 1000.0, **service})
    return parse_config(d)


def speckle(cfg: Config, seed: int) -> np.ndarray:
    """A random speckle image of the first plane's size."""
    p = cfg.imaging.planes[0]
    return np.random.default_rng(seed).integers(0, 256, size=(p.height_px, p.width_px), dtype=np.uint8)


class Rig:
    """A Cycle, its fakes, the supervisor, the controls and (started by ``async with``) a real
    cycle watchdog over a fake off line that shares the fake output."""

    def __init__(self, cfg: Config | None = None, watchdog: bool = True, budget_s: float | None = 1.0):
        self.cfg = cfg = cfg or config()
        self.kin = kinematics.build(cfg.robot)
        self.sources = [FakeFrameSource(p.name, tuple(p.spacing_mm)) for p in cfg.imaging.planes]
        self.axes = [FakeAxis(f"axis:{j}", h) for j, h in zip(self.kin.joint_names, cfg.robot.home, strict=True)]
        self.power = FakePowerOutput()
        self.focus = FakeFocus()
        self.line = FakeOffLine(self.power)
        self.supervisor = Supervisor()
        self.controls = Controls()
        self.outcomes: list[CycleOutcome] = []
        self.calibration_refusals: list[str] = []  # what the calibration chain says against arming
        self.watchdog = (
            CycleWatchdog(
                lambda: self.cycle.alive_t, lambda: self.line, cfg.service.watchdog_ms / 1000.0, lambda _: None
            )
            if watchdog
            else None
        )
        self.cycle = Cycle(
            cfg,
            self.sources,
            self.axes,
            self.power,
            self.kin,
            self.supervisor,
            self.controls,
            self.outcomes.append,
            watchdog=self.watchdog,
            focus=self.focus,
        )
        if budget_s is not None:  # beyond the configuration's range: no deadline miss from this machine's load
            self.cycle.budget = budget_s
        self.image = speckle(cfg, 0)

    async def __aenter__(self) -> Rig:
        for dev in (self.power, self.focus, *self.axes, *self.sources):
            await dev.connect()
        for dev in (self.power, self.focus, *self.axes):
            await dev.activate()
        if self.watchdog is not None:
            self.watchdog.start()
        self.cycle.warm_up()
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self.watchdog is not None:
            self.watchdog.stop()

    async def step(self, n: int = 1, images: list[np.ndarray] | None = None, age_s: float = 0.0) -> CycleOutcome:
        """``n`` cycles, each on a fresh frame pair captured ``age_s`` ago; the last outcome."""
        out = None
        for _ in range(n):
            t = time.monotonic() - age_s
            for i, s in enumerate(self.sources):
                s.push(images[i] if images is not None else self.image, t)
            out = await self.cycle.once()
            assert out is not None, f"no outcome: {self.supervisor.faults}"
        assert out is not None
        return out

    def consent(self) -> None:
        """The operator tracks at the planned level, arms and fires."""
        self.controls.tracking = True
        self.controls.planned_level = self.cfg.hifu.planned_level
        now = time.monotonic()
        ok, why = self.supervisor.arm(now)
        assert ok, why
        ok, why = self.supervisor.fire(now)
        assert ok, why

    async def powered(self) -> CycleOutcome:
        """Consent, then cycles until the power law lets power on (settle_cycles); the outcome."""
        self.consent()
        out = await self.step(self.cfg.target.settle_cycles + 1)
        assert out.verdict.enable and self.power.powered, out.verdict.reasons
        return out


class RigService:
    """RunningService over the rig's cycle and fakes (what Service does over real devices)."""

    def __init__(self, rig: Rig):
        self.rig = rig
        self.audited: list[tuple[str, dict[str, Any]]] = []

    def latest_outcome(self) -> CycleOutcome | None:
        return self.rig.cycle.latest

    def cycle_counters(self) -> dict[str, int]:
        return dict(vars(self.rig.cycle.counters))

    def power_output(self) -> tuple[float, bool]:
        return self.rig.power.output

    def power_status(self) -> dict[str, Any]:
        return power_status(self.rig.power)

    def device_report(self) -> list[dict[str, Any]]:
        r = self.rig
        return [{"name": d.name, "state": d.state.value, "reason": d.fault_reason} for d in (r.power, *r.axes)]

    def off_path_ready(self) -> bool:
        return self.rig.watchdog is not None and self.rig.watchdog.ready

    def calibration_refusals(self) -> list[str]:
        return list(self.rig.calibration_refusals)

    def guard_ready(self) -> bool | None:
        return None

    def guard_state(self) -> str | None:
        return None

    def off_first(self, why: str) -> None:
        if self.rig.watchdog is not None:
            self.rig.watchdog.off_now(why)

    def recording_status(self) -> dict[str, Any] | None:
        return None

    def audit(self, event: str, **values: Any) -> None:
        self.audited.append((event, values))

    def power_off_soon(self, why: str) -> None:
        asyncio.get_running_loop().create_task(self.rig.power.safe_off(), name=f"power off ({why})")

    async def activate_power_output(self) -> DeviceState | None:
        p = self.rig.power
        if p.state is DeviceState.INACTIVE:
            await p.activate()
        elif p.state is not DeviceState.ACTIVE:
            return p.state
        return None

    async def activate_axes(self) -> tuple[str, DeviceState] | None:
        for a in self.rig.axes:
            if a.state is DeviceState.INACTIVE:
                await a.activate()
            elif a.state is not DeviceState.ACTIVE:
                return a.name, a.state
        return None

    async def reset_faulted_devices(self) -> list[str]:
        for a in self.rig.axes:
            if a.state is DeviceState.FAULT:
                await a.reset_fault()
                if self.rig.controls.following:
                    await a.activate()
        return []

    def restart_servo(self, keep_moves: bool = False) -> None:
        self.rig.cycle.restart_servo(keep_moves)

    @property
    def template_kind(self) -> str:
        return self.rig.cycle.template_kind

    def use_templates(self, tpls: Any) -> None:
        self.rig.cycle.use_templates(tpls)


def operations_on(rig: Rig) -> Operations:
    """The operator's commands over ``rig``, wired as the service wires them (``o.rig`` is the rig)."""
    svc: RunningService = RigService(rig)
    o = Operations(rig.cfg, rig.supervisor, rig.controls, svc)
    rig.cycle.on_outcome = o.on_outcome
    o.rig = rig  # type: ignore[attr-defined]
    return o
