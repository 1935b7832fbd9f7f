"""Configuration: one TOML file, loaded once at start-up, validated into typed models.

Every model forbids unknown keys (a misspelled key is an error, not a silent default),
every number carries its unit in its name or description, and ranges are checked. The
default ``config.toml`` at the repository root is the documented reference; it runs the
whole system on the built-in simulator.

:func:`load_config` raises :class:`~niuts_daemon.errors.ConfigError` listing *every*
problem found, each naming the key path (``imaging.planes[1].spacing_mm``).
"""

from __future__ import annotations

import math
import sys
import tomllib
import typing
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, Field, ValidationError, ValidationInfo, model_validator
from pydantic_core import ErrorDetails

from drivers import registry

# the backends' models live beside the backends; re-exported here for those who compose a config
from drivers.focus.config import SimFocusBackend, UartFocusBackend  # noqa: F401
from drivers.imaging.config import (  # noqa: F401
    IgtlFramesBackend,
    ReplayFramesBackend,
    SimFramesBackend,
    V4l2FramesBackend,
)
from drivers.motion.config import CanBusConfig, Cia402AxisBackend, SclAxisBackend, SimAxisBackend  # noqa: F401
from drivers.power.config import ModbusPowerBackend, SimPowerBackend  # noqa: F401
from drivers.settings import Model
from niuts_daemon.errors import ConfigError

#: The servo-error limits of the NIUTS paper (eq. 4 and 5), in mm. A configured limit may
#: be tighter, never looser.
ERROR_LIMIT_MM = {"stone": 1.5, "tumour": 2.5}

DEFAULT_CONFIG_PATH = Path(__file__).with_name("default_config.toml")


def _rigid(m: list[list[float]], info: ValidationInfo) -> list[list[float]]:
    """A 4x4 rigid transform: finite, last row [0, 0, 0, 1], a proper rotation."""
    what = info.field_name
    a = np.asarray(m, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} has a non-finite entry")
    if not np.allclose(a[3], [0, 0, 0, 1]):
        raise ValueError(f"{what}: last row must be [0, 0, 0, 1]")
    r = a[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or not math.isclose(np.linalg.det(r), 1.0, abs_tol=1e-6):
        raise ValueError(f"{what}: the 3x3 rotation part is not a proper rotation")
    return m


Matrix4 = Annotated[list[Annotated[list[float], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)]
#: a pose: a 4x4 rigid transform (mm), checked as one
RigidMatrix = Annotated[Matrix4, AfterValidator(_rigid)]


class ServiceConfig(Model):
    """Timing of the per-frame cycle and of the service."""

    frame_rate_hz: float = Field(30.0, gt=0, le=200, description="expected frame rate of every plane, Hz")
    cycle_budget_ms: float = Field(10.0, gt=0, le=100, description="deadline from frame arrival to device writes, ms")
    stale_frame_periods: float = Field(
        2.0, ge=1.0, le=10.0, description="no frame within this many periods of the last frames latches a fault"
    )
    stale_off_periods: float = Field(
        1.4,
        ge=1.0,
        le=10.0,
        description="no frame within this many periods of the last frames turns power off at once (withheld until "
        "fresh frames come; stale_frame_periods, at least this, latches the fault)",
    )
    late_tolerance: int = Field(
        0,
        ge=0,
        le=100,
        description="late cycles, stale-frame waits or late drive replies (the SCL axis) within late_window_s that "
        "only withhold power (off at once, kept off until a cycle is on time and the drive answers in time again) "
        "instead of latching a fault; 0: every one latches (niuts_daemon.lateness)",
    )
    late_window_s: float = Field(10.0, gt=0, le=3600.0, description="the window late_tolerance counts in, s")
    treatment_records: str | None = Field(
        None, description="directory for the per-session treatment record (JSON lines, fsync'd); none: no record"
    )
    watchdog_ms: float = Field(
        40.0,
        ge=10.0,
        le=1000.0,
        description="the cycle watchdog turns power off when the cycle shows no sign of life for this long, ms",
    )
    pair_tolerance_ms: float = Field(
        8.0, gt=0, le=100, description="max capture-time skew between the planes of one cycle, ms"
    )
    summary_interval_s: float = Field(1.0, gt=0, le=60, description="period of the summary log line, s")
    auto_track: bool = Field(True, description="start tracking as soon as the first frame arrives")
    auto_follow: bool = Field(True, description="start following (moving the robot) once tracking is trusted")
    startup_timeout_s: float = Field(20.0, gt=0, le=600, description="time allowed to connect every device, s")

    @property
    def frame_period_s(self) -> float:
        """The frame period, s."""
        return 1.0 / self.frame_rate_hz

    @model_validator(mode="after")
    def _stale_limits(self) -> ServiceConfig:
        if self.stale_off_periods > self.stale_frame_periods:
            raise ValueError(
                f"stale_off_periods ({self.stale_off_periods:g}) is over stale_frame_periods "
                f"({self.stale_frame_periods:g}): power must go off no later than the fault latches"
            )
        return self


class LogConfig(Model):
    """Logging: JSON lines for the journal, readable console output on a terminal."""

    format: Literal["auto", "json", "console"] = "auto"
    level: Literal["debug", "info", "warning", "error"] = "info"


class TargetConfig(Model):
    """What is being treated; sets the servo-error limit beyond which power is zero."""

    kind: Literal["stone", "tumour"] = "stone"
    error_limit_mm: float | None = Field(
        None, gt=0, description="servo-error limit, mm; default and maximum: 1.5 (stone), 2.5 (tumour)"
    )
    min_correlation: float = Field(0.6, gt=0, lt=1, description="correlation below which tracking is not trusted")
    plan_reference: Literal["plan_start", "spot"] = Field(
        "plan_start",
        description='an absolute plan\'s image monitoring: "plan_start" compares every spot with the templates and '
        'the target of the plan\'s start; "spot" cuts them again when each spot has settled, before its power (for '
        "spots further out of the imaging plane than its speckle stays correlated; a patient who moved between "
        "spots is then not seen)",
    )
    planning_min_correlation: float = Field(
        0.5,
        gt=0,
        lt=1,
        description="an absolute plan with its planning scan (the plan's volume): at each spot the live image must "
        "match the scan resliced at the robot's pose at least this well, and the tissue must not have moved from it "
        "by more than the error budget (niuts_daemon.planning.registration)",
    )
    estimate_margin_mm: float = Field(
        0.6,
        ge=0,
        le=2.0,
        description="how far the servo-error estimate itself may be off "
        "(tracking, calibration, latency), mm: the power law reaches zero this much before the limit",
    )
    settle_cycles: int = Field(
        3,
        ge=1,
        le=100,
        description="the power law uses the largest servo error of the last "
        "this many cycles: a jittering or oscillating estimate, or a focus still settling, gets no power",
    )
    acting_error: bool = Field(
        True,
        description="cap either law's level by the error over the interval the power acts in (the target along the "
        "breathing forecast against the focus going from the drives' position to this cycle's setpoint, until the "
        "stale-frame off), zero model_margin_mm before the limit: safer against a servo that overshoots or lags "
        "while the frame ages",
    )
    power_law: Literal["margin", "predicted"] = Field(
        "margin",
        description='"margin": the measured error, worst of settle_cycles, zero estimate_margin_mm before the limit; '
        '"predicted": the error predicted over the interval the power acts in, plus its measured uncertainty '
        "(niuts_daemon.power_law)",
    )
    confidence: float = Field(
        0.9,
        ge=0.5,
        lt=1.0,
        description="predicted law: the quantile of the error's moves over the horizon taken as uncertainty",
    )
    uncertainty_span_s: float = Field(
        5.0,
        ge=0,
        le=60.0,
        description="predicted law: its uncertainty is measured over at least this long after the loop (re)starts "
        "before it gives power, s: a breath, so that the quantile has seen the breath's fast phase",
    )
    model_margin_mm: float = Field(
        0.5,
        ge=0,
        le=2.0,
        description="what no residual shows (calibration, a bias common to every frame, the forecast's miss), mm: "
        "the predicted law's margin and the acting error's (bench/treatment.py measures the estimate against "
        "the ground truth)",
    )

    @model_validator(mode="after")
    def _limit_not_above_paper(self) -> TargetConfig:
        cap = ERROR_LIMIT_MM[self.kind]
        if self.error_limit_mm is not None and self.error_limit_mm > cap:
            raise ValueError(f"error_limit_mm {self.error_limit_mm} exceeds the {cap} mm limit for a {self.kind}")
        limit = self.error_limit_mm if self.error_limit_mm is not None else cap
        if self.estimate_margin_mm >= limit:
            raise ValueError(f"estimate_margin_mm {self.estimate_margin_mm} leaves nothing of the {limit} mm limit")
        if self.model_margin_mm >= limit:
            raise ValueError(f"model_margin_mm {self.model_margin_mm} leaves nothing of the {limit} mm limit")
        return self

    @property
    def limit_mm(self) -> float:
        """The servo-error limit in force, mm."""
        return self.error_limit_mm if self.error_limit_mm is not None else ERROR_LIMIT_MM[self.kind]


class JointLimit(Model):
    """Range and speed of one joint (mm or degrees, per second)."""

    name: str = Field(min_length=1)
    min: float
    max: float
    max_speed: float = Field(gt=0, description="joint speed limit, mm/s (linear) or deg/s (rotary)")
    max_accel: float | None = Field(
        None, gt=0, description="joint acceleration limit for the servo, mm/s^2 or deg/s^2 (none: speed limit only)"
    )

    @model_validator(mode="after")
    def _ordered(self) -> JointLimit:
        if not self.min < self.max:
            raise ValueError(f"joint {self.name}: min {self.min} must be below max {self.max}")
        return self


class FiveDofDesign(Model):
    """Design parameters of the 5-DOF parallel-link robot (breast paper, Table 3), mm and deg."""

    l1: float = Field(80.0, gt=0)
    l2: float = Field(80.0, gt=0)
    l3: float = Field(80.0, gt=0)
    l4: float = Field(200.0, gt=0)
    l5: float = Field(200.0, gt=0)
    l34: float = Field(100.0, gt=0)
    l35: float = Field(100.0, gt=0)
    fx: float = Field(40.0, description="focus F from joint A along link A-C, mm")
    fy: float = Field(164.0, description="focus F from joint A across link A-C, mm")
    omega_deg: float = Field(90.0, description="angle between the HIFU beam and link A-C, deg")
    min_singularity_deg: float = Field(
        5.0,
        ge=0,
        lt=90,
        description="refuse poses this close to a singular configuration (A, C, B aligned; a link A-J4 or B-J5 on the rail or upright), deg",
    )


class RobotConfig(Model):
    """Kinematic model and joint limits."""

    model: Literal["xyz_stage", "five_dof_parallel"] = "xyz_stage"
    five_dof: FiveDofDesign = Field(default_factory=FiveDofDesign, description="design of the five_dof_parallel model")
    joints: list[JointLimit] = Field(min_length=1)
    home: list[float] = Field(description="joint values at start-up and after homing (mm / deg)")
    focus_in_ee_mm: list[float] = Field(
        min_length=3, max_length=3, description="HIFU focus in the end-effector frame, mm"
    )

    @model_validator(mode="after")
    def _home_inside(self) -> RobotConfig:
        if len(self.home) != len(self.joints):
            raise ValueError(f"home has {len(self.home)} values for {len(self.joints)} joints")
        for j, h in zip(self.joints, self.home, strict=True):
            if not j.min <= h <= j.max:
                raise ValueError(f"home value {h} of joint {j.name} is outside [{j.min}, {j.max}]")
        return self


#: each device's backends, as the registry has them: one registration per backend (drivers.registry)
if typing.TYPE_CHECKING:  # the same unions spelled out for the type checker (the registry builds them at run time)
    FramesBackend = SimFramesBackend | ReplayFramesBackend | V4l2FramesBackend | IgtlFramesBackend
    AxisBackend = SimAxisBackend | Cia402AxisBackend | SclAxisBackend
    PowerBackend = SimPowerBackend | ModbusPowerBackend
    FocusBackend = SimFocusBackend | UartFocusBackend
else:
    FramesBackend = registry.config_union("frames")
    AxisBackend = registry.config_union("axis")
    PowerBackend = registry.config_union("power")
    FocusBackend = registry.config_union("focus")


class PlaneConfig(Model):
    """One imaging plane: its frame source, geometry and tracking ROI."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_-]+$")
    source: FramesBackend
    width_px: int = Field(400, ge=32, le=4096)
    height_px: int = Field(300, ge=32, le=4096)
    spacing_mm: list[Annotated[float, Field(gt=0, le=5)]] = Field(
        min_length=2, max_length=2, description="pixel size (u, v), mm/px"
    )
    image_to_probe: RigidMatrix = Field(
        description="pose of the image frame (mm, origin at the top-left pixel) in the probe frame"
    )
    roi_px: list[Annotated[int, Field(ge=0)]] = Field(
        min_length=4, max_length=4, description="template ROI x, y, w, h in px"
    )
    template_file: str | None = Field(
        None, description="robust template (.npz from `niuts template build`) for tracking.method = robust"
    )

    @model_validator(mode="after")
    def _roi_inside(self) -> PlaneConfig:
        x, y, w, h = self.roi_px
        if w < 8 or h < 8:
            raise ValueError(f"roi_px {self.roi_px}: template must be at least 8x8 px")
        if x + w > self.width_px or y + h > self.height_px:
            raise ValueError(f"roi_px {self.roi_px} does not fit a {self.width_px}x{self.height_px} image")
        return self


class ImagingConfig(Model):
    """Imaging planes (one probe or two perpendicular probes) and calibration."""

    planes: list[PlaneConfig] = Field(min_length=1, max_length=2)
    probe_to_ee: RigidMatrix = Field(
        description="pose of the probe frame in the end-effector frame (calibration, eq. 7)"
    )

    @model_validator(mode="after")
    def _unique(self) -> ImagingConfig:
        names = [p.name for p in self.planes]
        if len(set(names)) != len(names):
            raise ValueError(f"plane names must be unique, got {names}")
        return self


class TrackingConfig(Model):
    """Template tracking."""

    method: Literal["plain", "robust"] = Field(
        "plain",
        description="plain: the first frame's ROI (eq. 1-3); robust: each plane's template_file (NIUTS robust template, phase bank, prediction)",
    )
    search_radius_px: int = Field(40, ge=2, le=400, description="search window half-size around the last position, px")
    reacquire_frames: int = Field(
        3, ge=1, le=100, description="consistent frames needed before a re-acquired target is trusted"
    )
    max_jump_px: float = Field(12.0, gt=0, description="a frame-to-frame jump larger than this is a loss, px")
    max_depth_disagreement_mm: float = Field(
        1.5, gt=0, description="two planes disagreeing on depth by more is a loss, mm"
    )
    bank_agreement: int = Field(
        2, ge=1, le=16, description="robust: bank entries that must agree on the target's place before it is trusted"
    )
    max_forecast_disagreement_mm: float = Field(
        2.0, gt=0, description="a target further from the servo's breathing forecast is not trusted, mm"
    )


class ServoConfig(Model):
    """Visual servo: focus follows the target."""

    gain: float = Field(0.7, gt=0, le=1, description="fraction of the remaining error corrected per cycle")
    lead_s: float = Field(
        0.02, ge=0, le=0.5, description="feed-forward horizon beyond the frame's age: command-to-motion latency, s"
    )
    velocity_smoothing: float = Field(
        0.3, gt=0, le=1, description="weight of the newest velocity sample (exponential smoothing)"
    )
    prediction: Literal["pattern", "velocity", "none"] = Field(
        "pattern",
        description="goal across the latency: the breathing-pattern forecast, the velocity feed-forward, or the last measured target",
    )
    feed_forward: bool = Field(
        False,
        description="feed the predicted target velocity forward into the joint setpoints, so that the gain corrects "
        "only the error (without it, a goal moving at v lags by v dt (1 - gain) / gain)",
    )


class AxisConfig(Model):
    """A motor axis driving one joint of the robot model."""

    joint: str = Field(min_length=1)
    drive: AxisBackend
    max_status_age_ms: float = Field(100.0, gt=0, description="actual position older than this is a fault, ms")


class MotionConfig(Model):
    """The motor axes, one per robot joint."""

    axes: list[AxisConfig] = Field(min_length=1)


class HifuConfig(Model):
    """HIFU output: the amplifier drive level (fraction of the calibrated full scale)."""

    output: PowerBackend
    planned_level: float = Field(0.5, ge=0, le=1, description="planned drive level, fraction of full scale")
    write_timeout_ms: float = Field(20.0, gt=0, le=1000, description="a power write slower than this is a fault, ms")
    unplanned_max_continuous_s: float = Field(
        10.0, gt=0, le=3600, description="without a plan: power on for this long without a break stops it, s"
    )
    unplanned_max_energy_level_s: float = Field(
        20.0, gt=0, le=36000, description="without a plan: this much energy in the session (level x s) stops it"
    )


class FocusConfig(Model):
    """Focus data to the HIFU driver."""

    driver: FocusBackend


class NoiseConfig(Model):
    """Standing level (0 = off .. 1 = strong) of each noise factor of the NIUTS paper."""

    nf1: float = Field(0.1, ge=0, le=1, description="NF1 thermal/electronic noise (speckle is always present)")
    nf2: float = Field(1.0, ge=0, le=1, description="NF2 acoustic shadows of the stone and the rib, when present")
    nf3: float = Field(0.0, ge=0, le=1, description="NF3 texture change: out-of-plane decorrelation")
    nf4: float = Field(0.0, ge=0, le=1, description="NF4 confusing bubbles around the focus")
    nf5: float = Field(0.0, ge=0, le=1, description="NF5 blur from mechanical oscillation")
    nf6: float = Field(0.0, ge=0, le=1, description="NF6 loss of acoustic contact (fraction of the aperture)")


class NoiseEvent(Model):
    """A noise factor set to ``level`` from ``start_s`` for ``duration_s`` (room time)."""

    factor: Literal["nf1", "nf2", "nf3", "nf4", "nf5", "nf6"]
    start_s: float = Field(ge=0)
    duration_s: float = Field(gt=0)
    level: float = Field(ge=0, le=1)


class ChainErrorConfig(Model):
    """How far the simulated room's TRUE calibration chain is from the typed-in one (``imaging``).

    The room renders with the true chain; the daemon maps with the typed-in one unless it is
    given a calibrated chain file. Each error is a rigid offset in the frame it corrects: the
    true ``probe_to_ee`` is the typed-in one times the offset (in the probe frame), each plane's
    true ``image_to_probe`` the typed-in one times its offset (in the image frame, about the
    top-left pixel). Rotations are rotation vectors (axis times angle), deg. All zero: the
    typed-in chain is exact (the default room, which runs on the typed-in configuration).
    """

    probe_to_ee_mm: list[Annotated[float, Field(ge=-20, le=20)]] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3, description="translation of the true probe_to_ee's offset, mm"
    )
    probe_to_ee_deg: list[Annotated[float, Field(ge=-10, le=10)]] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3, description="rotation vector of that offset, deg"
    )
    image_to_probe_mm: list[Annotated[float, Field(ge=-20, le=20)]] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3, description="every plane's image_to_probe offset, mm"
    )
    image_to_probe_deg: list[Annotated[float, Field(ge=-10, le=10)]] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3, description="rotation vector of that offset, deg"
    )


class BreastConfig(Model):
    """The breast phantom of the simulated room (``[sim] phantom = "breast"``): breast tissue above
    the skin, water below it (the patient lies prone over the robot's water tank, Tang et al.),
    and a hypoechoic ellipsoid lesion of known shape. Base frame, mm; z up, into the breast."""

    lesion_center_mm: list[Annotated[float, Field(ge=-500, le=500)]] = Field(
        [20.0, 0.0, 300.0], min_length=3, max_length=3, description="the lesion's centre in the base frame, mm"
    )
    lesion_semi_axes_mm: list[Annotated[float, Field(ge=1, le=30)]] = Field(
        [6.0, 4.5, 4.5], min_length=3, max_length=3, description="its semi-axes along x, y, z before the yaw, mm"
    )
    lesion_yaw_deg: float = Field(0.0, ge=-180, le=180, description="its rotation about base z, deg")
    lesion_echo: float = Field(
        0.15, ge=0, lt=1, description="its backscatter relative to the glandular tissue's (hypoechoic: below 1)"
    )
    skin_z_mm: float = Field(270.0, ge=-500, le=500, description="base z of the skin: water below, breast above, mm")
    half_width_mm: float = Field(
        40.0, ge=10, le=150, description="the breast's extent about the lesion along x and y (and above it), mm"
    )
    drift_mm: list[Annotated[float, Field(ge=-20, le=20)]] = Field(
        [0.0, 0.0, 0.0],
        min_length=3,
        max_length=3,
        description="a slow drift of the whole breast (the patient settling): this far, reached linearly, mm",
    )
    drift_s: float = Field(60.0, gt=0, le=3600, description="... over this time from the room's start, then still, s")

    @model_validator(mode="after")
    def _lesion_in_the_breast(self) -> BreastConfig:
        c, a = self.lesion_center_mm, self.lesion_semi_axes_mm
        if c[2] - max(a) <= self.skin_z_mm:
            raise ValueError(
                f"lesion_center_mm: the lesion (z {c[2]:g} - {max(a):g} mm) must lie above the skin (skin_z_mm {self.skin_z_mm:g})"
            )
        if max(a) + 5.0 > self.half_width_mm:
            raise ValueError(f"half_width_mm: {self.half_width_mm:g} mm leaves no tissue around a {max(a):g} mm lesion")
        return self


class SimConfig(Model):
    """The simulated patient and treatment room (used by every ``sim`` backend)."""

    seed: int = Field(1, ge=0)
    breathing_pp_mm: list[Annotated[float, Field(ge=0, le=60)]] = Field(
        [15.0, 3.0, 6.0],
        min_length=3,
        max_length=3,
        description="peak-to-peak respiratory motion along robot x, y, z, mm",
    )
    breathing_period_s: float = Field(4.0, ge=1.0, le=20.0, description="mean respiratory period, s")
    breathing_shape_n: int = Field(2, ge=1, le=6, description="Lujan cos^2n exponent n (larger: longer exhale pause)")
    period_jitter: float = Field(
        0.1, ge=0, le=0.5, description="cycle-to-cycle relative variation of period and amplitude"
    )
    drift_mm: float = Field(
        1.0, ge=0, le=10, description="amplitude of the slow baseline drift (a random direction), mm"
    )
    drift_period_s: float = Field(120.0, ge=10, le=3600, description="period of that drift, s")
    stone: bool = Field(False, description="a 3 mm kidney stone at the focus, casting an acoustic shadow")
    rib: bool = Field(False, description="a rib under the skin casting an acoustic shadow")
    renderer: Literal["scatterers", "speckle-field"] = Field(
        "scatterers",
        description="how the room forms its frames: 'speckle-field' warps the tissue's echo, computed once, by the"
        " motion (about 4 ms a plane); 'scatterers' splats every scatterer every frame (about 9 ms a plane)",
    )
    render_fifo: int = Field(
        0,
        ge=0,
        le=99,
        description="the renderer's SCHED_FIFO priority, below the daemon's (0: normal scheduling, whatever the room"
        " was started with); it stands for the scanner, a machine of its own",
    )
    noise: NoiseConfig = Field(default_factory=lambda: NoiseConfig())
    events: list[NoiseEvent] = Field(default_factory=list, description="timed noise-factor changes")
    chain_error: ChainErrorConfig = Field(
        default_factory=lambda: ChainErrorConfig(),
        description="the room's true calibration chain against the typed-in one (0: exact)",
    )
    phantom: Literal["kidney", "breast"] = Field(
        "kidney",
        description="the patient: 'kidney' (the NIUTS abdomen, breathing) or 'breast' (Tang et al.: a lesion of"
        " known shape in breast tissue, [sim.breast]; rendered by 'scatterers' only)",
    )
    breast: BreastConfig = Field(default_factory=lambda: BreastConfig(), description="the breast phantom")

    @model_validator(mode="after")
    def _breast_renderer(self) -> SimConfig:
        if self.phantom == "breast" and self.renderer != "scatterers":
            # the speckle field is built once around the planes' home poses; the breast workflow
            # scans and treats tens of mm away from home with the beam turned
            raise ValueError(
                f"renderer: the breast phantom is rendered by 'scatterers' (got {self.renderer!r}: the speckle field"
                " covers only the reach about the planes' home poses)"
            )
        return self


class ControlConfig(Model):
    """The operator's control socket (``niuts ctl``): a Unix socket, newline-delimited JSON."""

    socket: str | None = Field(
        None,
        description="socket path; default $RUNTIME_DIRECTORY/control.sock "
        "(systemd), else $XDG_RUNTIME_DIR/niuts/control.sock, else /tmp/niuts-UID/control.sock",
    )
    mode: int = Field(0o660, ge=0, le=0o777, description="the socket's file mode")
    group: str | None = Field(None, description="group that owns the socket (who may connect at all)")
    operator_users: list[str] = Field(
        default_factory=list,
        description="users (names or uids) allowed to arm, fire, acknowledge, load plans, shut down",
    )
    operator_groups: list[str] = Field(default_factory=list, description="groups (names or gids) allowed the same")
    allow_service_user: bool = Field(
        True, description="the daemon's own user is an operator (the simulator; set false on the treatment PC)"
    )
    fire_by_other_operator: bool = Field(
        False, description="another operator may fire what one armed (default: who armed must fire)"
    )
    max_clients: int = Field(
        16, ge=1, le=256, description="connections served in full; beyond, a connection may only send STOP"
    )
    idle_timeout_s: float = Field(
        60.0,
        gt=0,
        le=86400,
        description="a connection that sends nothing for this long (and watches nothing) is closed, s",
    )
    stop_only_timeout_s: float = Field(
        2.0, gt=0, le=60, description="a connection beyond max_clients has this long to send its STOP, s"
    )
    max_request_bytes: int = Field(
        16384, ge=256, le=1 << 20, description="a longer request line is refused and the connection closed"
    )
    rate_per_s: float = Field(
        50.0, gt=0, le=10000, description="requests per second per connection (STOP is never limited)"
    )
    rate_burst: int = Field(100, ge=1, le=100000)


class GuardConfig(Model):
    """The guard process (``niuts guard``): an off path outside the daemon's process, with its own
    connection to a Modbus TCP output module (``niuts_daemon/guard.py``)."""

    enabled: bool = Field(True, description="spawn the guard when the output is Modbus TCP (arming needs it ready)")
    guard_ms: float = Field(
        30.0, ge=5.0, le=1000.0, description="no heartbeat from the daemon for this long: the guard turns power off, ms"
    )
    poll_ms: float = Field(
        2.0, ge=0.5, le=50.0, description="how often the guard looks at the daemon's state and heartbeat, ms"
    )
    priority: int = Field(
        70, ge=0, le=99, description="the guard's SCHED_FIFO priority, above the daemon's (0: normal scheduling)"
    )
    start_timeout_s: float = Field(10.0, gt=0, le=120, description="time allowed for the guard to connect, s")


class RecordingConfig(Model):
    """Session recordings (``niuts ctl record start``): HDF5 files, written off the cycle."""

    directory: str = Field(
        "recordings", min_length=1, description="where session files go (relative: to the working directory)"
    )
    queue_frames: int = Field(
        256,
        ge=8,
        le=100000,
        description="cycles buffered for the writer; beyond, frames are dropped from the recording (and the drop recorded)",
    )
    frames_every: int = Field(
        1, ge=1, le=1000, description="keep the images of every n-th cycle (the other data of every cycle)"
    )


class CalibrationConfig(Model):
    """The measured calibration chain (``niuts calibrate chain``) and what arming accepts of it."""

    file: str | None = Field(
        None,
        description="chain file (JSON); when valid its transforms replace imaging.probe_to_ee and each plane's "
        "image_to_probe and spacing_mm, and arming is refused while it is missing, changed, too old or over a limit",
    )
    required: bool = Field(False, description="refuse to arm without a calibration file (the treatment PC)")
    max_age_days: float = Field(365.0, gt=0, description="refuse to arm with a chain older than this, days")
    max_validation_3d_mm: float = Field(2.0, gt=0, le=10, description="limit on each probe's validation 3-D error, mm")
    max_hand_eye_residual_mm: float = Field(1.0, gt=0, le=10, description="limit on the hand-eye residual, mm")
    max_hand_eye_residual_deg: float = Field(0.5, gt=0, le=10, description="limit on the hand-eye residual, deg")


class StreamingConfig(Model):
    """The OpenIGTLink server for 3D Slicer (OpenIGTLinkIF): each plane's IMAGE with its
    ImageToReference, the probe, target, focus and plan spots as TRANSFORMs, status STRINGs.
    Its own process, reading the live snapshot: it never delays the cycle."""

    enabled: bool = Field(False, description="serve OpenIGTLink to 3D Slicer")
    host: str = Field("127.0.0.1", min_length=1, description="address to listen on (0.0.0.0: every interface)")
    port: int = Field(18944, ge=1, le=65535, description="TCP port (18944: OpenIGTLink's)")


class WebConfig(Model):
    """The read-only live page in a browser: both planes with the tracked box and the focus,
    correlation and servo error over the last 30 s, power and mode, faults. It commands nothing."""

    enabled: bool = Field(False, description="serve the live page")
    host: str = Field("127.0.0.1", min_length=1, description="address to listen on (keep it on localhost)")
    port: int = Field(8944, ge=0, le=65535, description="TCP port (0: any free one, printed in the log)")
    socket: str | None = Field(None, description="serve on this Unix socket instead of TCP (behind a proxy)")
    group: str | None = Field(None, description="group that owns the Unix socket (the operators')")


class Config(Model):
    """The whole configuration file."""

    service: ServiceConfig = ServiceConfig()
    log: LogConfig = LogConfig()
    target: TargetConfig = TargetConfig()
    robot: RobotConfig
    imaging: ImagingConfig
    tracking: TrackingConfig = TrackingConfig()
    servo: ServoConfig = ServoConfig()
    motion: MotionConfig
    hifu: HifuConfig
    focus: FocusConfig
    control: ControlConfig = ControlConfig()
    guard: GuardConfig = GuardConfig()
    recording: RecordingConfig = RecordingConfig()
    streaming: StreamingConfig = StreamingConfig()
    web: WebConfig = WebConfig()
    sim: SimConfig = SimConfig()
    calibration: CalibrationConfig = CalibrationConfig()

    @model_validator(mode="after")
    def _robust_needs_templates(self) -> Config:
        if self.tracking.method == "robust":
            missing = [p.name for p in self.imaging.planes if not p.template_file]
            if missing:
                raise ValueError(f"tracking.method = robust needs imaging.planes[].template_file for planes {missing}")
        return self

    @model_validator(mode="after")
    def _axes_cover_joints(self) -> Config:
        joints = [j.name for j in self.robot.joints]
        axes = [a.joint for a in self.motion.axes]
        missing = [j for j in joints if j not in axes]
        unknown = [a for a in axes if a not in joints]
        dup = sorted({a for a in axes if axes.count(a) > 1})
        problems = []
        if missing:
            problems.append(f"joints without an axis: {missing}")
        if unknown:
            problems.append(f"axes for unknown joints: {unknown} (robot joints are {joints})")
        if dup:
            problems.append(f"joints with more than one axis: {dup}")
        if problems:
            raise ValueError("motion.axes: " + "; ".join(problems))
        return self

    @model_validator(mode="after")
    def _drives_follow_their_servo(self) -> Config:
        # cyclic synchronous position turns each period's change of the servo's velocity into a
        # step: a drive limited below the servo's acceleration lags it into a following error
        joints = {j.name: j for j in self.robot.joints}
        slow = []
        for a in self.motion.axes:
            j = joints.get(a.joint)
            acc = getattr(a.drive, "max_accel", None)
            if a.drive.backend == "cia402" and acc is not None and j is not None and j.max_accel is not None:
                if acc < j.max_accel:
                    slow.append(f"{a.joint}: the drive's max_accel {acc:g} is below the servo's {j.max_accel:g}")
        if slow:
            raise ValueError(
                "motion.axes[].drive.max_accel: the drive cannot follow its servo (robot.joints[].max_accel) "
                "without a following error: " + "; ".join(slow)
            )
        return self


def _backend_tags(model: type[BaseModel]) -> dict[str, frozenset[str]]:
    """The keys that hold a device's backend (``source``, ``drive``, ...) and their backends' names.

    Pydantic puts the chosen backend's name in an error's path right after such a key
    (``motion.axes[0].drive.cia402.bogus``); it is not a key of the file, so it is left out of
    the path a person reads. Derived from the models, which the registry composes.
    """
    out: dict[str, frozenset[str]] = {}
    for key, f in model.model_fields.items():
        members = [a for a in _models_in(f.annotation)]
        if f.discriminator == "backend":
            out[key] = frozenset(m.model_fields["backend"].default for m in members)
            continue
        for m in members:
            for k, tags in _backend_tags(m).items():
                out[k] = out.get(k, frozenset()) | tags
    return out


def _models_in(annotation: object) -> list[type[BaseModel]]:
    """The models an annotation holds (through lists, unions and optionals)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for a in typing.get_args(annotation) for m in _models_in(a)]


def _format_loc(loc: tuple) -> str:
    """A pydantic error location as the key path of the file: ``imaging.planes[1].spacing_mm``."""
    out = ""
    prev: object = None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(prev, str) and part in BACKEND_TAGS.get(prev, ()):
            pass  # the discriminator's tag, not a key of the file
        else:
            out += ("." if out else "") + str(part)
        prev = part
    return out or "(top level)"


def _describe(err: ErrorDetails) -> str:
    key = _format_loc(err["loc"])
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{key}: unknown key (misspelled?)"
    if kind == "missing":
        return f"{key}: required key is missing"
    msg = err["msg"]
    if kind.endswith("_type") or kind.endswith("_parsing"):
        return f"{key}: wrong type: {msg} (got {err.get('input')!r})"
    return f"{key}: {msg}" + (
        f" (got {err['input']!r})" if kind not in ("value_error", "assertion_error") and "input" in err else ""
    )


BACKEND_TAGS = _backend_tags(Config)


def parse_config(data: dict, path: str = "<config>") -> Config:
    """Validate already-parsed TOML data; raise ConfigError naming every bad key."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(path, [_describe(e) for e in exc.errors()]) from exc


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a configuration file (the packaged default when ``path`` is None)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(str(p), [f"cannot read file: {exc.strerror}"]) from exc
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(str(p), [f"not UTF-8 text: {exc}"]) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), [f"not valid TOML: {exc}"]) from exc
    return parse_config(data, str(p))


def load_or_report(path: str | Path | None, prog: str = "niuts") -> Config | None:
    """For a command line: the validated configuration, or None after every problem was printed
    on stderr under ``prog``'s name (the command then exits 2, a bad configuration)."""
    try:
        return load_config(path)
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
