"""The daemon's devices, built from its configuration: each backend gets its own model and a small spec.

A backend never sees the whole :class:`~niuts_daemon.config.Config`: the service hands it its
own configuration model and a frozen spec of what it needs from the rest (the joint's range
and the cycle's period for an axis; the plane's name, size and geometry for a frame source),
through :func:`drivers.registry.create`.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers import registry
from drivers.base import AxisSpec, FocusDriver, FocusSpec, FrameSource, MotorAxis, PlaneSpec, PowerOutput, PowerSpec
from drivers.imaging.health import MonitoredSource
from niuts_daemon.config import AxisConfig, Config, PlaneConfig


def plane_spec(p: PlaneConfig, index: int) -> PlaneSpec:
    """What the frame source of plane ``p`` (number ``index``) needs to know of its plane."""
    return PlaneSpec(
        name=p.name,
        index=index,
        width_px=p.width_px,
        height_px=p.height_px,
        spacing_mm=(float(p.spacing_mm[0]), float(p.spacing_mm[1])),
        image_to_probe=tuple(tuple(float(v) for v in row) for row in p.image_to_probe),
    )


def axis_spec(cfg: Config, axis: AxisConfig) -> AxisSpec:
    """What the drive of ``axis`` needs to know of its joint and of the cycle."""
    joints = {j.name: j for j in cfg.robot.joints}
    if axis.joint not in joints:
        raise ValueError(f"axis for joint {axis.joint!r}, which is not in the robot model")
    j = joints[axis.joint]
    return AxisSpec(
        joint=j.name,
        min=j.min,
        max=j.max,
        max_speed=j.max_speed,
        period_s=cfg.service.frame_period_s,
        max_status_age_s=axis.max_status_age_ms / 1000.0,
        max_accel=j.max_accel,
    )


def power_spec(cfg: Config) -> PowerSpec:
    """What the HIFU output needs beyond its own model."""
    return PowerSpec(write_timeout_s=cfg.hifu.write_timeout_ms / 1000.0)


def device_context(cfg: Config) -> registry.DeviceContext:
    """The context the backends of one daemon share (the simulated room gets the whole configuration as data)."""
    return registry.DeviceContext(cfg.model_dump(mode="json"), cfg.service.startup_timeout_s)


@dataclass(frozen=True)
class Devices:
    """Every device of one daemon: a frame source per plane, an axis per joint (in ``joints`` order), the output, the focus link."""

    sources: list[FrameSource]
    axes: list[MotorAxis]
    power: PowerOutput
    focus: FocusDriver


def build(cfg: Config, ctx: registry.DeviceContext, joints: tuple[str, ...]) -> Devices:
    """Build (not connect) every device the configuration names; the axes in the order of ``joints``."""
    sources: list[FrameSource] = [
        MonitoredSource(registry.create("frames", p.source, plane_spec(p, i), ctx))
        for i, p in enumerate(cfg.imaging.planes)
    ]
    by_joint = {a.joint: a for a in cfg.motion.axes}
    axes: list[MotorAxis] = [
        registry.create("axis", by_joint[j].drive, axis_spec(cfg, by_joint[j]), ctx) for j in joints
    ]
    power: PowerOutput = registry.create("power", cfg.hifu.output, power_spec(cfg), ctx)
    focus: FocusDriver = registry.create("focus", cfg.focus.driver, FocusSpec(), ctx)
    return Devices(sources, axes, power, focus)
