"""The calibration chain: image pixels to robot base (breast paper eq. 5-7). Pure functions.

``B_xi_U = B_xi_E . E_xi_P . P_xi_I . I_xi_U`` where ``I_xi_U`` scales pixels to mm (the
plane's ``spacing_mm``), ``P_xi_I`` is the plane's ``image_to_probe``, ``E_xi_P`` the
hand-eye calibration ``probe_to_ee`` and ``B_xi_E`` the end-effector pose from the robot's
forward kinematics.
"""

from __future__ import annotations

import numpy as np

from niuts_daemon.config import Config


def as_matrix(rows) -> np.ndarray:
    """A 4x4 float array from a config matrix (list of rows)."""
    m = np.asarray(rows, dtype=float)
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {m.shape}")
    return m


def image_to_ee(cfg: Config, plane: int) -> np.ndarray:
    """E_xi_I = E_xi_P . P_xi_I for one plane."""
    return as_matrix(cfg.imaging.probe_to_ee) @ as_matrix(cfg.imaging.planes[plane].image_to_probe)
