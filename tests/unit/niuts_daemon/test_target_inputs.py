"""Inputs that change the target or the dose: booleans are never numbers, arming and firing
are refused while a template acquisition runs, a plan or following off is refused while power
may be on, who armed must fire (unless configured), and a session without a plan is limited in
continuous irradiation time and energy."""

from __future__ import annotations

import contextlib
import tomllib
from types import SimpleNamespace

import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.errors import ConfigError
from niuts_daemon.operations import Operations, Refused
from niuts_daemon.operator import requests as P
from safety.interlocks import Verdict
from safety.supervisor import Mode, Supervisor
from tests.paths import DEFAULT_CONFIG
from tests.unit.niuts_daemon.cycle_rig import Rig, RigService, config


def _cfg(**hifu):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["hifu"].update(hifu)
    return parse_config(d)


def test_a_boolean_is_not_a_number_in_the_config_or_in_a_plan():
    with pytest.raises(ConfigError, match="planned_level"):
        _cfg(planned_level=True)
    with pytest.raises(P.RequestError, match="boolean is not a number: level"):
        P.parse_request(b'{"cmd": "plan", "spots": [{"offset_mm": [0, 0, 0], "level": true, "dwell_s": 1}]}', 4096)
    with pytest.raises(P.RequestError, match="offset_mm"):
        P.parse_request(b'{"cmd": "plan", "spots": [{"offset_mm": [0, true, 0], "level": 0.5, "dwell_s": 1}]}', 4096)


def test_who_armed_must_fire_unless_configured():
    s = Supervisor()
    assert s.arm(0.0, operator="alice")[0]
    ok, why = s.fire(0.1, operator="bob")
    assert not ok and "armed by alice" in why and s.mode is Mode.ARMED
    assert s.fire(0.2, operator="alice")[0]
    s2 = Supervisor(fire_by_other_operator=True)
    s2.arm(0.0, operator="alice")
    assert s2.fire(0.1, operator="bob")[0]


@contextlib.asynccontextmanager
async def _ops(cfg):
    """The operator's commands over a real cycle on the fakes (tests/unit/niuts_daemon/cycle_rig)."""
    async with Rig(cfg) as rig:
        ops = Operations(rig.cfg, rig.supervisor, rig.controls, RigService(rig))
        rig.cycle.on_outcome = ops.on_outcome
        yield ops, rig


async def test_target_changing_inputs_are_refused_while_power_may_be_on():
    async with _ops(config()) as (ops, _rig):
        ops.template_job = object()  # an acquisition is running
        with pytest.raises(Refused, match="template acquisition"):
            await ops.arm("op")
        ops.template_job = None
        await ops.arm("op")
        with pytest.raises(Refused, match="stop first"):
            ops.load_plan("p", [{"offset_mm": [0, 0, 0], "level": 0.5, "dwell_s": 1}])
        with pytest.raises(Refused, match="stop first"):
            await ops.follow(False)
        ops.template_job = object()
        with pytest.raises(Refused, match="template acquisition"):
            await ops.fire("op")


async def test_a_session_without_a_plan_stops_at_its_continuous_time_and_energy_limits():
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    cfg = config()
    cfg = parse_config(
        {
            **cfg.model_dump(exclude_none=True),
            "hifu": {
                **d["hifu"],
                "planned_level": 0.5,
                "unplanned_max_continuous_s": 1.0,
                "unplanned_max_energy_level_s": 1.2,
            },
        }
    )
    async with _ops(cfg) as (ops, rig):
        sup = rig.supervisor
        on = SimpleNamespace(cycle_ms=1.0, frames=(), verdict=Verdict(0.5, True, ()), t_end=0.0)
        off = SimpleNamespace(cycle_ms=1.0, frames=(), verdict=Verdict(0.0, False, ("x",)), t_end=0.0)

        async def irradiate(t0: float, seconds: float, out=on) -> float:
            t = t0
            while t < t0 + seconds and sup.mode is Mode.IRRADIATING:
                t += 0.05
                ops.on_outcome(SimpleNamespace(**{**vars(out), "t_end": t}))
            return t

        await ops.arm("op")
        await ops.fire("op")
        t = await irradiate(0.0, 0.8)
        assert sup.mode is Mode.IRRADIATING
        ops.on_outcome(SimpleNamespace(**{**vars(off), "t_end": t + 0.05}))  # a break: continuous time restarts
        t = await irradiate(t + 0.05, 0.9)
        assert sup.mode is Mode.IRRADIATING  # 0.9 s on without a break, under 1.0 s
        t = await irradiate(t, 5.0)
        assert sup.mode is Mode.DISARMED  # 1.0 s without a break
        assert ops.unplanned_energy_level_s < 1.2
        await ops.arm("op")
        await ops.fire("op")
        for _ in range(10):  # on in short bursts: never 1 s without a break, but the energy adds up
            t = await irradiate(t, 0.5)
            ops.on_outcome(SimpleNamespace(**{**vars(off), "t_end": t + 0.05}))
            t += 0.05
        assert sup.mode is Mode.DISARMED
        assert 1.2 <= ops.unplanned_energy_level_s < 1.3
