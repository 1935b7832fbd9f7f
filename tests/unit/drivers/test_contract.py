"""Every registered backend is built alike and implements its device's Protocol in full.

The service uses nothing of a device but what drivers.base declares, so a backend that lacks
a declared capability (a fault handler, the fast off path, the output's link state) must fail
here, not at run time in the room.
"""

from __future__ import annotations

import pytest

from drivers import registry
from drivers.base import (
    AxisSpec,
    Device,
    DeviceState,
    FocusDriver,
    FocusSpec,
    FrameSource,
    MotorAxis,
    PlaneSpec,
    PowerOutput,
    PowerSpec,
)
from drivers.errors import DeviceError

PROTOCOL = {"frames": FrameSource, "axis": MotorAxis, "power": PowerOutput, "focus": FocusDriver}
I4 = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))
SPEC = {
    "frames": PlaneSpec("p", 0, 400, 300, (0.3, 0.3), I4),
    "axis": AxisSpec("J2", -100.0, 100.0, 45.2, 1 / 30, 0.1),
    "power": PowerSpec(0.02),
    "focus": FocusSpec(),
}
REQUIRED = {  # the keys a backend's model has no default for
    ("frames", "replay"): {"path": "x.mha"},
    ("axis", "cia402"): {"bus": {"interface": "virtual", "channel": "c"}, "node_id": 2, "counts_per_unit": 100.0},
    ("axis", "scl"): {"port": "/dev/null"},
    ("focus", "uart"): {"port": "/dev/null"},
}


def _build(r: registry.Registration):
    cfg = r.config.model_validate({"backend": r.name, **REQUIRED.get((r.kind, r.name), {})})
    return registry.create(r.kind, cfg, SPEC[r.kind], registry.DeviceContext())


@pytest.mark.parametrize("r", registry.BACKENDS, ids=lambda r: f"{r.kind}:{r.name}")
def test_every_backend_implements_its_protocol(r):
    dev = _build(r)
    assert isinstance(dev, Device) and isinstance(dev, PROTOCOL[r.kind])
    assert dev.state is DeviceState.UNCONFIGURED and dev.fault_reason is None
    assert dev.name  # every device names itself in its errors


@pytest.mark.parametrize("r", registry.registrations("axis"), ids=lambda r: r.name)
def test_an_axis_reports_its_faults_where_it_was_told(r):
    dev = _build(r)
    seen: list[tuple[object, str]] = []
    dev.set_fault_handler(lambda d, why: seen.append((d, why)))
    dev._fault("test")  # what every driver calls when it detects a failure
    assert seen == [(dev, "test")] and dev.state is DeviceState.FAULT and dev.fault_reason == "test"
    dev._fault("again")  # latched: told once
    assert len(seen) == 1
    assert dev.heartbeat_overdue(0.0) is None  # not enabled: never overdue


@pytest.mark.parametrize("r", [r for r in registry.registrations("axis") if r.name != "sim"], ids=lambda r: r.name)
def test_a_real_axis_refuses_setpoints_outside_its_joint(r):
    dev = _build(r)
    dev._state = DeviceState.ACTIVE  # the guard comes before any I/O
    for bad, why in ((float("nan"), "non-finite"), (100.5, "outside \\[-100, 100\\]")):
        with pytest.raises(DeviceError, match=why):
            dev.command(bad)


def test_an_output_with_a_dropped_link_says_so():
    r = next(r for r in registry.registrations("power") if r.name == "modbus")
    dev = _build(r)
    assert not dev.link_up and dev.connects == 0  # not connected yet: no client


def _members(proto: type) -> set[str]:
    """Every public name a Protocol declares, its bases' included."""
    return {n for c in proto.__mro__ if c.__module__ == "drivers.base" for n in vars(c) if not n.startswith("_")}


@pytest.mark.parametrize(
    "fake, proto",
    [
        ("FakeFrameSource", FrameSource),
        ("FakeAxis", MotorAxis),
        ("FakePowerOutput", PowerOutput),
        ("FakeFocus", FocusDriver),
    ],
)
def test_each_fake_has_every_member_its_protocol_declares(fake, proto):
    """The in-memory fakes stand in for real devices in the unit tests: a member added to a
    Protocol and not to its fake would let those tests pass on code that fails on a device."""
    from drivers import fakes

    dev = getattr(fakes, fake)("fake")
    missing = sorted(m for m in _members(proto) if not hasattr(dev, m))
    assert not missing, f"{fake} lacks {missing} of {proto.__name__}"


def test_the_type_checkers_backend_unions_are_the_registrys():
    """niuts_daemon/config.py spells the backend unions out under TYPE_CHECKING for mypy, and
    builds them from the registry at run time: a backend registered but not spelt out (or the
    reverse) would be checked by mypy against the wrong type. Read the spelt-out unions from
    the source and compare them with the registry, kind by kind."""
    import ast
    import inspect

    from drivers import registry
    from niuts_daemon import config

    names = {"FramesBackend": "frames", "AxisBackend": "axis", "PowerBackend": "power", "FocusBackend": "focus"}
    tree = ast.parse(inspect.getsource(config))
    branch = next(
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.If) and isinstance(n.test, ast.Attribute) and n.test.attr == "TYPE_CHECKING"
    )
    spelt: dict[str, set[str]] = {}
    for stmt in branch.body:
        assert isinstance(stmt, ast.Assign) and isinstance(stmt.targets[0], ast.Name)
        spelt[stmt.targets[0].id] = {n.id for n in ast.walk(stmt.value) if isinstance(n, ast.Name)}
    assert set(spelt) == set(names)
    for var, kind in names.items():
        assert spelt[var] == {r.config.__name__ for r in registry.registrations(kind)}, var
