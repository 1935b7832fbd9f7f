"""The chain checked end to end (breast paper section 3.3, Table 5): known points seen in the image.

Each observation is a point whose true position in the robot base is known independently (a
wire-grid intersection or a fiducial, registered with the tracker's pen), the pixel where the
image shows it, and the end-effector's pose at that moment (``B_xi_E``, from the forward
kinematics of the joints or given directly). The calibrated chain maps the pixel into the base,

    B_p = B_xi_E . E_xi_P . P_xi_I . I_xi_U . (u, v, 0, 1),

and the differences to the true positions, along the base axes and as a distance, are the
chain's error as Table 5 reports it (mean and standard deviation of dx, dy, dz, dd).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from niuts_daemon.calibration.chain import Chain
from niuts_daemon.calibration.phantom import CalibrationError


def image_to_base(chain: Chain, plane: str, ee_to_base: np.ndarray, uv) -> np.ndarray:
    """The base position (mm) of pixel ``uv`` of ``plane`` with the end-effector at ``ee_to_base``."""
    sx, sy = chain.spacing_mm(plane)
    p = np.array([uv[0] * sx, uv[1] * sy, 0.0, 1.0])
    return (ee_to_base @ chain.probe_to_ee() @ chain.image_to_probe(plane) @ p)[:3]


@dataclass
class CheckResult:
    """Per-point differences (mapped minus true, base axes, mm)."""

    deltas: np.ndarray  # (n, 3)
    planes: list[str]

    def summary(self) -> dict:
        """Table 5: mean and std of dx, dy, dz and dd (mm), with the count and the largest dd."""
        dd = np.linalg.norm(self.deltas, axis=1)
        cols = np.column_stack([self.deltas, dd])
        return {
            "points": int(len(dd)),
            "mean_mm": {k: float(v) for k, v in zip(("dx", "dy", "dz", "dd"), cols.mean(axis=0), strict=True)},
            "std_mm": {k: float(v) for k, v in zip(("dx", "dy", "dz", "dd"), cols.std(axis=0), strict=True)},
            "max_dd_mm": float(dd.max()),
        }


def check_points(chain: Chain, points: list[dict]) -> CheckResult:
    """Map every observation's pixel through the chain and compare with its true base position."""
    if not points:
        raise CalibrationError("chain check: no observation")
    deltas, planes = [], []
    for i, p in enumerate(points):
        plane = p["plane"]
        if plane not in chain.data["planes"]:
            raise CalibrationError(f"chain check: observation {i}: the chain has no plane {plane!r}")
        got = image_to_base(chain, plane, np.asarray(p["ee_to_base"], float), p["pixel"])
        deltas.append(got - np.asarray(p["truth_mm"], float))
        planes.append(plane)
    return CheckResult(np.array(deltas), planes)


def load_points(path: str | Path, kinematics=None) -> list[dict]:
    """Observations from JSON: ``{"points": [{"plane", "pixel": [u, v], "truth_mm": [x, y, z],
    "ee_to_base": 4x4 | "joints": [...]}]}``; joints need ``kinematics`` (its forward model)."""
    try:
        data = json.loads(Path(path).read_text())
        raw = data["points"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(f"{path}: expected JSON with a list 'points': {exc}") from None
    out = []
    for i, p in enumerate(raw):
        try:
            item: dict = {"plane": str(p["plane"]), "pixel": [float(v) for v in p["pixel"]][:2]}
            item["truth_mm"] = [float(v) for v in p["truth_mm"]]
            if "ee_to_base" in p:
                item["ee_to_base"] = np.asarray(p["ee_to_base"], float).reshape(4, 4)
            elif "joints" in p:
                if kinematics is None:
                    raise CalibrationError(f"{path}: point {i} gives joints: pass --config for the robot's kinematics")
                item["ee_to_base"] = kinematics.forward(np.asarray(p["joints"], float))
            else:
                raise KeyError("ee_to_base or joints")
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{path}: point {i}: missing or bad {exc}") from None
        if len(item["truth_mm"]) != 3 or len(item["pixel"]) != 2:
            raise CalibrationError(f"{path}: point {i}: pixel needs 2 numbers and truth_mm 3")
        out.append(item)
    return out
