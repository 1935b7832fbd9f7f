"""``niuts calibrate probe``: a whole fCal-style probe calibration from files, and its JSON report.

Inputs: a tracked calibration sequence and a separate validation sequence (PLUS ``.igs.mha`` /
``.igs.nrrd`` with ProbeToTracker and ReferenceToTracker per frame) and a PLUS device set
holding the phantom. Every image is segmented on our own (:mod:`.segmentation`).

**Labelling from the data.** Which N is on top in the image and which end of a line is wire 1
depend on how the phantom was scanned, not on the software; a wrong choice makes the N geometry
inconsistent across frames and the fit's residual many times larger. Every labelling that
segments at least ``MIN_FRAMES`` calibration frames is fitted, and the one with the smallest
calibration residual wins; all are reported (``labelling.candidates``).
"""

from __future__ import annotations

import datetime as dt
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.imaging.plus import read_sequence
from niuts_daemon.calibration import probe
from niuts_daemon.calibration.phantom import CalibrationError, Phantom, read_phantom
from niuts_daemon.errors import FrameError

METHOD = "N-wire (fCal): own segmentation, per-row least squares with 3-sigma outlier rejection"


def sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class ProbeCalibration:
    """The result of a probe calibration: the matrix, what it was made from, and its errors."""

    image_to_probe: np.ndarray
    phantom: Phantom
    calibration: probe.Observations
    validation: probe.Observations
    kept: np.ndarray
    top_first: bool
    wire1_right: bool
    candidates: list[dict]
    inputs: dict[str, dict[str, str]]
    date: str
    image_size: tuple[int, int]  # width, height (px)

    def report(self) -> dict:
        """The JSON report (the contract's keys first: image_to_probe, validation_3d_mm, calibration_3d_mm, frames_used)."""
        m = self.image_to_probe
        v3 = probe.stats(probe.errors_3d(self.validation, m))
        c3 = probe.stats(probe.errors_3d(self.calibration, m))
        names = [w.name for nw in self.phantom.nwires for w in nw.wires]
        e2v = probe.errors_2d(self.validation, m, self.phantom)
        e2c = probe.errors_2d(self.calibration, m, self.phantom)

        def per_wire(e: np.ndarray) -> dict:
            return {
                n: {"mean": np.nanmean(e[:, j], axis=0).tolist(), "std": np.nanstd(e[:, j], axis=0).tolist()}
                for j, n in enumerate(names)
            }

        return {
            "image_to_probe": m.tolist(),
            "validation_3d_mm": v3.as_dict(),
            "calibration_3d_mm": c3.as_dict(),
            "frames_used": int(len(self.calibration.frames)),
            "validation_frames_used": int(len(self.validation.frames)),
            "frames_with_pose": {"calibration": self.calibration.tried, "validation": self.validation.tried},
            "equations_kept": {"kept": int(self.kept.sum()), "of": int(self.kept.size)},
            "pixel_size_mm": [float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1]))],
            "image_size_px": list(self.image_size),
            "validation_wire_3d_mm": probe.stats(probe.wire_distances(self.validation, m, self.phantom)).as_dict(),
            "validation_2d_px": per_wire(e2v),
            "calibration_2d_px": per_wire(e2c),
            "labelling": {
                "first_nwire_on_top": self.top_first,
                "wire1_on_right": self.wire1_right,
                "candidates": self.candidates,
            },
            "segmented_points": {
                "calibration": {
                    int(i): d.reshape(-1, 2).tolist()
                    for i, d in zip(self.calibration.frames, self.calibration.dots, strict=True)
                },
                "validation": {
                    int(i): d.reshape(-1, 2).tolist()
                    for i, d in zip(self.validation.frames, self.validation.dots, strict=True)
                },
            },
            "method": METHOD,
            "date": self.date,
            "inputs": self.inputs,
        }


def calibrate_probe(calibration: str | Path, validation: str | Path, phantom_file: str | Path) -> ProbeCalibration:
    """Calibrate from the two sequences and the device set; raise CalibrationError naming what was wrong."""
    phantom = read_phantom(phantom_file)
    try:
        cal = read_sequence(calibration)
        val = read_sequence(validation)
    except FrameError as exc:
        raise CalibrationError(str(exc)) from None
    seg_cal = probe.segment_sequence(cal, phantom, (True, False))
    fits: list[probe.Fit] = []
    candidates = []
    for top_first, segmented in seg_cal.items():
        for wire1_right in (True, False):
            cand: dict = {"first_nwire_on_top": top_first, "wire1_on_right": wire1_right, "frames": len(segmented)}
            if len(segmented) >= probe.MIN_FRAMES:
                try:
                    f = probe.fit(cal, phantom, segmented, top_first, wire1_right)
                except CalibrationError as exc:
                    cand["failed"] = str(exc)
                else:
                    cand["calibration_3d_mm"] = probe.stats(probe.errors_3d(f.obs, f.image_to_probe)).mean
                    fits.append(f)
            candidates.append(cand)
    if not fits:
        best = max(len(s) for s in seg_cal.values())
        raise CalibrationError(
            f"{calibration}: the N pattern was found in {best} of {len(cal)} frames; "
            f"at least {probe.MIN_FRAMES} are needed (is this the phantom of {phantom_file}?)"
        )
    best_fit = min(fits, key=lambda f: probe.stats(probe.errors_3d(f.obs, f.image_to_probe)).mean)
    seg_val = probe.segment_sequence(val, phantom, (best_fit.top_first,))[best_fit.top_first]
    if not seg_val:
        raise CalibrationError(f"{validation}: the N pattern was found in none of its {len(val)} frames")
    obs_val = probe.observations(val, phantom, seg_val, best_fit.wire1_right)
    inputs = {
        name: {"path": str(p), "sha256": sha256(p)}
        for name, p in (("calibration", calibration), ("validation", validation), ("phantom", phantom_file))
    }
    return ProbeCalibration(
        best_fit.image_to_probe,
        phantom,
        best_fit.obs,
        obs_val,
        best_fit.kept,
        best_fit.top_first,
        best_fit.wire1_right,
        candidates,
        inputs,
        dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        (int(cal.frames.shape[2]), int(cal.frames.shape[1])),
    )
