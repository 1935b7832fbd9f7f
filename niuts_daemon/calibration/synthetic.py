"""Synthetic N-wire scans with a known answer: where each wire crosses the image, and images of it.

Used by the tests and the benchmark: for an ImageToProbe matrix and probe poses in the phantom,
each wire's crossing of the image plane is computed exactly (px), optionally disturbed, and
drawn as a blurred echo on speckle beside a long bright wall (which the segmentation must
reject), so the whole toolchain runs against ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.imaging.plus import Sequence
from niuts_daemon.calibration.phantom import Phantom


def wire_crossings(phantom: Phantom, image_to_probe: np.ndarray, probe_to_phantom: np.ndarray) -> np.ndarray:
    """(F, N, 3, 2) where each wire crosses the image plane (px), for F poses (F, 4, 4)."""
    ph2img = np.linalg.inv(image_to_probe) @ np.linalg.inv(probe_to_phantom)
    out = np.zeros((len(probe_to_phantom), len(phantom.nwires), 3, 2))
    for k, nw in enumerate(phantom.nwires):
        for j, w in enumerate(nw.wires):
            p0 = ph2img @ np.append(w.front, 1.0)
            p1 = ph2img @ np.append(w.back, 1.0)
            t = -p0[:, 2] / (p1[:, 2] - p0[:, 2])
            out[:, k, j] = p0[:, :2] + t[:, None] * (p1[:, :2] - p0[:, :2])
    return out


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def sweep_poses(
    phantom: Phantom,
    image_to_probe: np.ndarray,
    n: int,
    rng: np.random.Generator,
    image_size: tuple[int, int] = (820, 616),
    max_tilt_deg: float = 12.0,
) -> np.ndarray:
    """``n`` probe-to-phantom poses (n, 4, 4) whose image plane cuts every wire inside the image.

    The image stands across the wires (image x along the phantom's -x, so wire 1 is on the right;
    depth along -z, so the first N is on top), its centre over a random point along the wires,
    tilted up to ``max_tilt_deg`` about a random axis. ``image_to_probe`` must be a rotation
    times a per-axis scale (as a calibration result is, up to noise).
    """
    scale = np.linalg.norm(image_to_probe[:3, :3], axis=0)
    ends = np.array([p for nw in phantom.nwires for w in nw.wires for p in (w.front, w.back)])
    lo, hi = ends.min(axis=0), ends.max(axis=0)
    r0 = np.column_stack([[-1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]])
    centre_px = np.array([image_size[0] / 2, image_size[1] / 2, 0.0])
    poses: list[np.ndarray] = []
    for _ in range(200 * n):
        if len(poses) == n:
            break
        axis = rng.normal(0, 1, 3)
        r = _rodrigues(axis / np.linalg.norm(axis), np.radians(rng.uniform(0, max_tilt_deg))) @ r0
        centre = np.array([(lo[0] + hi[0]) / 2, rng.uniform(lo[1] + 5, hi[1] - 5), (lo[2] + hi[2]) / 2])
        img_to_ph = np.eye(4)
        img_to_ph[:3, :3] = r * scale
        img_to_ph[:3, 3] = centre - img_to_ph[:3, :3] @ centre_px
        p2ph = img_to_ph @ np.linalg.inv(image_to_probe)
        c = wire_crossings(phantom, image_to_probe, p2ph[None])[0]
        inside = (
            (c[..., 0] > 60) & (c[..., 0] < image_size[0] - 60) & (c[..., 1] > 60) & (c[..., 1] < image_size[1] - 60)
        )
        if inside.all():
            poses.append(p2ph)
    return np.array(poses)


def render(
    points: np.ndarray,
    rng: np.random.Generator,
    image_size=(820, 616),
    sigma_px: float = 2.5,
    amplitudes: np.ndarray | None = None,
) -> np.ndarray:
    """An MF B-mode-like image (uint8): speckle, a long bright wall near the bottom, an echo at each point
    (amplitude 220 grey levels unless ``amplitudes`` gives one per point)."""
    w, h = image_size
    pts = points.reshape(-1, 2)
    amp = np.full(len(pts), 220.0) if amplitudes is None else np.asarray(amplitudes, float)
    img = rng.gamma(2.0, 9.0, (h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    img += 180.0 * np.exp(-0.5 * ((yy - (h - 90)) / 3.0) ** 2)  # the tank's floor: long, must be rejected
    for (x, y), a in zip(pts, amp, strict=True):
        r = 4 * int(np.ceil(sigma_px))
        x0, y0 = int(x), int(y)
        sl = np.s_[max(0, y0 - r) : y0 + r + 1, max(0, x0 - r) : x0 + r + 1]
        img[sl] += a * np.exp(-0.5 * (((xx[sl] - x) ** 2 + (yy[sl] - y) ** 2) / sigma_px**2))
    return np.clip(img, 0, 255).astype(np.uint8)


def tracked_sequence(
    phantom: Phantom,
    image_to_probe: np.ndarray,
    probe_to_phantom: np.ndarray,
    rng: np.random.Generator,
    reference_to_tracker: np.ndarray | None = None,
) -> Sequence:
    """A PLUS-like tracked sequence of rendered frames for the given poses (ProbeToTracker, ReferenceToTracker)."""
    r2t = np.eye(4) if reference_to_tracker is None else reference_to_tracker
    pts = wire_crossings(phantom, image_to_probe, probe_to_phantom)
    frames = np.stack([render(p, rng) for p in pts])
    fields = []
    for p2ph in probe_to_phantom:
        p2t = r2t @ phantom.phantom_to_reference @ p2ph
        fields.append(
            {
                "ProbeToTrackerTransform": " ".join(f"{v:.9g}" for v in p2t.ravel()),
                "ProbeToTrackerTransformStatus": "OK",
                "ReferenceToTrackerTransform": " ".join(f"{v:.9g}" for v in r2t.ravel()),
                "ReferenceToTrackerTransformStatus": "OK",
            }
        )
    return Sequence(Path("<synthetic>"), frames, np.arange(len(frames)) * 0.1, (1.0, 1.0), "MF", {}, fields)


def write_scan(
    out_dir: str | Path,
    phantom: Phantom,
    image_to_probe: np.ndarray,
    frames: int,
    validation_frames: int,
    seed: int = 0,
) -> dict[str, str]:
    """Write a synthetic calibration and validation scan as PLUS sequence files, with the truth as JSON."""
    import json

    from drivers.imaging.plus import write_sequence

    rng = np.random.default_rng(seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r2t = np.eye(4)
    r2t[:3, :3] = _rodrigues(np.array([0.2, -0.4, 0.9]) / np.linalg.norm([0.2, -0.4, 0.9]), 0.8)
    r2t[:3, 3] = [250.0, 80.0, -40.0]
    paths = {}
    for name, n in (("calibration", frames), ("validation", validation_frames)):
        seq = tracked_sequence(phantom, image_to_probe, sweep_poses(phantom, image_to_probe, n, rng), rng, r2t)
        paths[name] = str(out / f"{name}.igs.mha")
        write_sequence(paths[name], seq.frames, seq.timestamps, (1.0, 1.0), seq.frame_fields)
    paths["truth"] = str(out / "truth.json")
    Path(paths["truth"]).write_text(json.dumps({"image_to_probe": image_to_probe.tolist(), "seed": seed}, indent=1))
    return paths


def default_image_to_probe() -> np.ndarray:
    """A plausible ImageToProbe for simulated scans: a rotation, 0.078 x 0.074 mm/px, an offset."""
    m = np.eye(4)
    m[:3, :3] = _rodrigues(np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8]), 0.7) * [0.078, 0.074, 0.076]
    m[:3, 3] = [10.0, 40.0, -5.0]
    return m
