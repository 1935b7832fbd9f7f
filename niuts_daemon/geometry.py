"""The calibration chain: image pixels to robot base (breast paper eq. 5-7). Pure functions.

``B_xi_U = B_xi_E . E_xi_P . P_xi_I . I_xi_U`` where ``I_xi_U`` scales pixels to mm (the
plane's ``spacing_mm``), ``P_xi_I`` is the plane's ``image_to_probe``, ``E_xi_P`` the
hand-eye calibration ``probe_to_ee`` and ``B_xi_E`` the end-effector pose from the robot's
forward kinematics.
"""

from __future__ import annotations

import numpy as np

from .config import Config


def as_matrix(rows) -> np.ndarray:
    """A 4x4 float array from a config matrix (list of rows)."""
    m = np.asarray(rows, dtype=float)
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {m.shape}")
    return m


def translation(t) -> np.ndarray:
    """A 4x4 pure translation."""
    m = np.eye(4)
    m[:3, 3] = t
    return m


def pixel_to_image_mm(u: float, v: float, spacing: tuple[float, float]) -> np.ndarray:
    """Homogeneous point of pixel (u, v) in the image frame {I}, mm (I_xi_U)."""
    return np.array([u * spacing[0], v * spacing[1], 0.0, 1.0])


def image_to_ee(cfg: Config, plane: int) -> np.ndarray:
    """E_xi_I = E_xi_P . P_xi_I for one plane."""
    return as_matrix(cfg.imaging.probe_to_ee) @ as_matrix(cfg.imaging.planes[plane].image_to_probe)


def plane_axes_in_base(cfg: Config, plane: int, base_from_ee: np.ndarray | None = None):
    """Unit vectors (u, v, normal) of a plane's image axes in the base frame."""
    m = (base_from_ee if base_from_ee is not None else np.eye(4)) @ image_to_ee(cfg, plane)
    r = m[:3, :3]
    return r[:, 0].copy(), r[:, 1].copy(), r[:, 2].copy()
