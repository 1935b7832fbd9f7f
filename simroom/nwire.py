"""An N-wire scan in the simulated room: the robot sweeps the probe over a wire phantom in a water
tank, an optical tracker sees the probe's marker and the phantom's reference, and the room
renders the wire echoes with its TRUE calibration chain (:mod:`simroom.truth`).

What it writes is what a real room's calibration session would give (PLUS files), so the
daemon's calibration code reads it with no parameter changed:

* ``phantom-<plane>.xml``: a PLUS device set with the phantom (``PhantomDefinition``: PLUS's fCal
  1.2 layout of three N's at twice its size, the room's probe having four times its pixel
  size), ``PhantomToReference`` and the ``Segmentation`` parameters for the room's images;
* ``<plane>-calibration.igs.mha`` and ``<plane>-validation.igs.mha``: tracked sequences
  (ProbeToTracker, ReferenceToTracker per frame, the tracker's noise on both);
* ``hand-eye.json``: robot poses (``ee_to_base``, the forward kinematics the robot reports),
  the tracker's view of the probe's marker (``marker_to_tracker``) and the tracker's registration
  to the base (``tracker_to_base``, which a Cartesian stage needs: it cannot rotate, so AX = XB
  alone leaves the marker's offset undetermined);
* ``truth.json``: the room's true chain, for checking a calibration against it.

The phantom is placed across each plane as the operator would place it from the typed-in
chain; the tracker's marker is the probe frame itself, so the probe calibration measures the
true ``image_to_probe`` and the hand-eye the true ``probe_to_ee``.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.imaging.plus import write_sequence
from niuts_daemon.config import Config
from simroom.truth import TruthRobot, image_to_ee, offset, true_image_to_probe, true_probe_to_ee

SCALE = 2.0
# PLUS's fCal phantom 1.2 (its device set's PhantomDefinition), mm: three N's 5 mm apart
FCAL_12_WIRES = (
    ((20.0, 0.0, 10.0), (20.0, 40.0, 10.0)),
    ((40.0, 0.0, 10.0), (25.0, 40.0, 10.0)),
    ((45.0, 0.0, 10.0), (45.0, 40.0, 10.0)),
    ((20.0, 0.0, 5.0), (20.0, 40.0, 5.0)),
    ((25.0, 0.0, 5.0), (45.0, 40.0, 5.0)),
    ((50.0, 0.0, 5.0), (50.0, 40.0, 5.0)),
    ((20.0, 0.0, 0.0), (20.0, 40.0, 0.0)),
    ((45.0, 0.0, 0.0), (25.0, 40.0, 0.0)),
    ((50.0, 0.0, 0.0), (50.0, 40.0, 0.0)),
)
WIRES = np.array(FCAL_12_WIRES) * SCALE  # (9, 2, 3)
CENTRE = np.array([35.0, 20.0, 5.0]) * SCALE  # the middle of the wires: placed under the ROI centre
FLOOR_Z_MM = -15.0 * SCALE  # the tank's floor below the wires (a long echo the segmentation must reject)
PHANTOM_TO_REFERENCE = offset([-30.0, 10.0, 55.0], [90.0, 0.0, 0.0])  # the reference marker on the phantom
TRACKER_TO_BASE = offset([800.0, -400.0, -1200.0], [60.0, 25.0, -40.0])  # the camera over the couch
ECHO_SIGMA_MM = (0.6, 0.4)  # a 0.3 mm nylon wire's echo: lateral, axial (wider than the tissue PSF)


@dataclass(frozen=True)
class ScanSettings:
    """How the calibration session is run."""

    frames: int = 40
    validation_frames: int = 20
    hand_eye_poses: int = 20
    noise_mm: float = 0.05  # tracker noise per axis (sd), a good optical tracker
    noise_deg: float = 0.05
    seed: int = 0


def phantom_to_base(cfg: Config, plane: int, rng: np.random.Generator) -> np.ndarray:
    """The phantom's pose: wires along the typed-in plane's normal, N's stacked in depth, its middle
    where the typed-in chain shows the ROI centre at home, placed by hand (off by up to 2 deg)."""
    robot = TruthRobot(cfg.robot)
    home = np.asarray(cfg.robot.home, dtype=float)
    nominal = robot.ee_pose(home) @ (
        np.array(cfg.imaging.probe_to_ee, float) @ np.array(cfg.imaging.planes[plane].image_to_probe, float)
    )
    u, v, n = nominal[:3, 0], nominal[:3, 1], nominal[:3, 2]
    m = np.eye(4)
    m[:3, :3] = np.column_stack([u, n, -v])  # phantom x across, y along the wires, z up toward the probe
    axis = rng.normal(size=3)
    m = m @ offset([0, 0, 0], axis / np.linalg.norm(axis) * rng.uniform(0.5, 2.0))
    roi = cfg.imaging.planes[plane].roi_px
    sp = cfg.imaging.planes[plane].spacing_mm
    centre = nominal @ [(roi[0] + (roi[2] - 1) / 2) * sp[0], (roi[1] + (roi[3] - 1) / 2) * sp[1], 0.0, 1.0]
    m[:3, 3] = centre[:3] - m[:3, :3] @ CENTRE
    return m


def crossings(image_to_base: np.ndarray, spacing: tuple[float, float], wires_base: np.ndarray) -> np.ndarray:
    """(9, 2) px where each wire crosses the image plane (MF image: column, row)."""
    inv = np.linalg.inv(image_to_base)
    a = wires_base[:, 0] @ inv[:3, :3].T + inv[:3, 3]
    b = wires_base[:, 1] @ inv[:3, :3].T + inv[:3, 3]
    t = -a[:, 2] / (b[:, 2] - a[:, 2])
    p = a[:, :2] + t[:, None] * (b[:, :2] - a[:, :2])
    return p / np.asarray(spacing)


def render(
    size: tuple[int, int],
    spacing: tuple[float, float],
    dots_px: np.ndarray,
    floor: tuple[float, float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """One B-mode frame of the tank (uint8): dark water, the floor (its height above the image
    plane is ``floor[0] * u + floor[1] * v + floor[2]`` mm at pixel (u, v)), a wire echo at each dot."""
    w, h = size
    su, sv = spacing
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    img = rng.gamma(2.0, 4.0, (h, w)).astype(np.float32)  # water and the electronics: faint speckle
    zf = floor[0] * uu + floor[1] * vv + floor[2]
    img += 170.0 * np.exp(-0.5 * (zf / 0.6) ** 2)
    sx, sy = ECHO_SIGMA_MM[0] / su, ECHO_SIGMA_MM[1] / sv
    for x, y in dots_px:
        r = int(4 * max(sx, sy)) + 1
        x0, y0 = int(x), int(y)
        sl = np.s_[max(0, y0 - r) : y0 + r + 1, max(0, x0 - r) : x0 + r + 1]
        a = 190.0 * rng.uniform(0.85, 1.0)
        img[sl] += a * np.exp(-0.5 * (((uu[sl] - x) / sx) ** 2 + ((vv[sl] - y) / sy) ** 2))
    img += rng.normal(0.0, 2.0, (h, w)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _noisy(m: np.ndarray, rng: np.random.Generator, noise_mm: float, noise_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return m @ offset(rng.normal(0.0, noise_mm, 3), axis / np.linalg.norm(axis) * rng.normal(0.0, noise_deg))


def _fmt(m: np.ndarray) -> str:
    return " ".join(f"{v:.9g}" for v in np.asarray(m).ravel())


class NWireScan:
    """The room's calibration session for one configuration."""

    def __init__(self, cfg: Config, settings: ScanSettings | None = None):
        self.cfg = cfg
        self.s = settings or ScanSettings()
        self.rng = np.random.default_rng(self.s.seed)
        self.robot = TruthRobot(cfg.robot)
        self.home = np.asarray(cfg.robot.home, dtype=float)
        self.lo = np.array([j.min for j in cfg.robot.joints], float)
        self.hi = np.array([j.max for j in cfg.robot.joints], float)
        self.probe_to_ee = true_probe_to_ee(cfg)

    def _joint_span(self, mm: float, deg: float) -> np.ndarray:
        """Per joint, the travel that moves no corner of any image more than ``mm`` (numerically, at
        home): 1:1 on a Cartesian stage; the 5-DOF mechanism's sliders tilt the beam and move the
        focus by many times their own travel. A rotation with nothing in reach of it is capped at ``deg``."""
        i2e = [image_to_ee(self.cfg, i) for i in range(len(self.cfg.imaging.planes))]
        corners = [
            m @ [u * p.spacing_mm[0], v * p.spacing_mm[1], 0.0, 1.0]
            for m, p in zip(i2e, self.cfg.imaging.planes, strict=True)
            for u in (0, p.width_px)
            for v in (0, p.height_px)
        ]
        base = self.robot.ee_pose(self.home)
        span = np.zeros(len(self.home))
        for j in range(len(self.home)):
            dq = np.zeros(len(self.home))
            dq[j] = 1e-3
            moved = self.robot.ee_pose(self.home + dq)
            rate = max(float(np.linalg.norm((moved - base) @ c)) for c in corners) / 1e-3  # mm per unit
            span[j] = min(mm / rate, mm) if rate > 1e-6 else mm
        if self.cfg.robot.model == "five_dof_parallel":
            span[0] = min(span[0], deg)  # J1 turns the mechanism about z, deg
        return span

    def _random_joints(self, span: np.ndarray) -> np.ndarray:
        return np.clip(self.home + self.rng.uniform(-1, 1, len(span)) * span, self.lo, self.hi)

    def marker_to_tracker(self, q: np.ndarray) -> np.ndarray:
        """The tracker's (noisy) view of the probe's marker for joints q."""
        true = np.linalg.inv(TRACKER_TO_BASE) @ self.robot.ee_pose(q) @ self.probe_to_ee
        return _noisy(true, self.rng, self.s.noise_mm, self.s.noise_deg)

    def sequence(self, plane: int, n: int, phantom: np.ndarray) -> tuple[np.ndarray, list[dict[str, str]]]:
        """``n`` frames of a sweep over the phantom with every wire inside the image, and their poses."""
        p = self.cfg.imaging.planes[plane]
        spacing = (float(p.spacing_mm[0]), float(p.spacing_mm[1]))
        wires = WIRES @ phantom[:3, :3].T + phantom[:3, 3]
        ref_to_base = phantom @ np.linalg.inv(PHANTOM_TO_REFERENCE)
        i2e = image_to_ee(self.cfg, plane)
        span = self._joint_span(12.0, 4.0)
        frames: list[np.ndarray] = []
        fields: list[dict[str, str]] = []
        for _ in range(400 * n):
            if len(frames) == n:
                break
            q = self._random_joints(span)
            try:
                i2b = self.robot.ee_pose(q) @ i2e
            except ValueError:  # outside the 5-DOF mechanism's working mode
                continue
            dots = crossings(i2b, spacing, wires)
            margin = 20
            if not (np.all(dots > margin) and np.all(dots < [p.width_px - margin, p.height_px - margin])):
                continue
            # the floor's height above each pixel, as an affine function of (u, v) px
            to_ph = np.linalg.inv(phantom) @ i2b
            zrow = to_ph[2]
            floor = (zrow[0] * spacing[0], zrow[1] * spacing[1], zrow[3] - FLOOR_Z_MM)
            frames.append(render((p.width_px, p.height_px), spacing, dots, floor, self.rng))
            r2t = _noisy(np.linalg.inv(TRACKER_TO_BASE) @ ref_to_base, self.rng, self.s.noise_mm, self.s.noise_deg)
            fields.append(
                {
                    "ProbeToTrackerTransform": _fmt(self.marker_to_tracker(q)),
                    "ProbeToTrackerTransformStatus": "OK",
                    "ReferenceToTrackerTransform": _fmt(r2t),
                    "ReferenceToTrackerTransformStatus": "OK",
                }
            )
        if len(frames) < n:
            raise ValueError(f"plane {p.name}: only {len(frames)} of {n} poses of the sweep show every wire")
        return np.stack(frames), fields

    def hand_eye(self) -> dict:
        """Robot poses and the tracker's view of the marker for the hand-eye calibration."""
        span = self._joint_span(30.0, 20.0)
        b_e: list[list] = []
        t_p: list[list] = []
        qs: list[list[float]] = []
        while len(b_e) < self.s.hand_eye_poses:
            q = self._random_joints(span)
            try:
                pose = self.robot.ee_pose(q)
            except ValueError:
                continue
            b_e.append(pose.tolist())
            t_p.append(self.marker_to_tracker(q).tolist())
            qs.append(q.tolist())
        return {"ee_to_base": b_e, "marker_to_tracker": t_p, "tracker_to_base": TRACKER_TO_BASE.tolist(), "joints": qs}

    def truth(self) -> dict:
        """The room's true chain (and the typed-in one), to check a calibration against."""
        planes = {}
        for i, p in enumerate(self.cfg.imaging.planes):
            rigid = true_image_to_probe(self.cfg, i)
            planes[p.name] = {
                "image_to_probe": rigid.tolist(),
                "image_to_probe_px": (rigid @ np.diag([p.spacing_mm[0], p.spacing_mm[1], 1.0, 1.0])).tolist(),
                "spacing_mm": list(p.spacing_mm),
                "typed_in_image_to_probe": p.image_to_probe,
            }
        return {
            "probe_to_ee": self.probe_to_ee.tolist(),
            "typed_in_probe_to_ee": self.cfg.imaging.probe_to_ee,
            "planes": planes,
            "chain_error": self.cfg.sim.chain_error.model_dump(),
        }

    def write(self, out_dir: str | Path) -> dict[str, str]:
        """Write the whole session (see the module's docstring); return the paths by role."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths: dict[str, str] = {}
        for i, p in enumerate(self.cfg.imaging.planes):
            phantom = phantom_to_base(self.cfg, i, self.rng)
            paths[f"{p.name}.phantom"] = str(out / f"phantom-{p.name}.xml")
            write_device_set(paths[f"{p.name}.phantom"], p.spacing_mm[0], (p.width_px, p.height_px))
            for role, n in (("calibration", self.s.frames), ("validation", self.s.validation_frames)):
                frames, fields = self.sequence(i, n, phantom)
                path = out / f"{p.name}-{role}.igs.mha"
                write_sequence(path, frames, np.arange(n) * 0.1, (1.0, 1.0), fields)
                paths[f"{p.name}.{role}"] = str(path)
        paths["hand_eye"] = str(out / "hand-eye.json")
        Path(paths["hand_eye"]).write_text(json.dumps(self.hand_eye()) + "\n")
        paths["truth"] = str(out / "truth.json")
        Path(paths["truth"]).write_text(json.dumps(self.truth(), indent=1) + "\n")
        return paths


def write_device_set(path: str | Path, spacing_mm: float, size: tuple[int, int]) -> None:
    """A PLUS device set with the room's phantom, its registration and segmentation parameters for its images."""
    root = ET.Element("PlusConfiguration", version="2.1")
    ET.SubElement(root, "DataCollection", StartupDelaySec="1.0")
    cd = ET.SubElement(root, "CoordinateDefinitions")
    ET.SubElement(cd, "Transform", From="Phantom", To="Reference", Matrix=_fmt(PHANTOM_TO_REFERENCE))
    w, h = size
    ET.SubElement(
        root,
        "Segmentation",
        ApproximateSpacingMmPerPixel=f"{spacing_mm:g}",
        MorphologicalOpeningCircleRadiusMm=f"{spacing_mm:g}",  # one pixel: the echo is a few pixels wide
        MorphologicalOpeningBarSizeMm="3.0",  # longer than a wire's echo, shorter than the floor
        ClipRectangleOrigin="10 10",
        ClipRectangleSize=f"{w - 20} {h - 20}",
        MaxLinePairDistanceErrorPercent="10",
        AngleToleranceDegrees="10",
        MaxAngleDifferenceDegrees="10",
        MinThetaDegrees="-70",
        MaxThetaDegrees="70",
        ThresholdImagePercent="10",
        CollinearPointsMaxDistanceFromLineMm="0.6",
        NumberOfMaximumFiducialPointCandidates="20",
    )
    pd = ET.SubElement(root, "PhantomDefinition")
    ET.SubElement(pd, "Description", Name="NIUTS room N-wire", Type="Multi-N", Version="fCal 1.2 x2")
    geo = ET.SubElement(pd, "Geometry")
    for k in range(3):
        pat = ET.SubElement(geo, "Pattern", Type="NWire")
        for j in range(3):
            a, b = WIRES[3 * k + j]
            ET.SubElement(pat, "Wire", Name=f"{3 * k + j + 1}", EndPointFront=_fmt(a), EndPointBack=_fmt(b))
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="unicode", xml_declaration=True)
