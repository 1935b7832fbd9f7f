"""Hand-eye calibration (AX = XB): the probe's tracker marker on the end-effector, ``E_xi_P`` of eq. 5.

The robot moves the end-effector to poses ``B_xi_E,i`` (forward kinematics); an external
tracker sees the probe's marker at ``T_xi_P,i``. With X = ``E_xi_P`` (marker to end-effector)
and the unknown but fixed ``B_xi_T`` (tracker in the base):

    B_xi_E,i . X . inv(T_xi_P,i) = B_xi_T   for every i,

which is OpenCV's eye-in-hand form (``calibrateHandEye``: gripper = end-effector, "camera" =
the marker, "target" = the tracker, target-to-camera = ``inv(T_xi_P,i)``). OpenCV offers five
solvers (Tsai-Lenz, Park-Martin, Horaud, Andreff, Daniilidis); :func:`solve_all` runs every
one so they can be compared, and :func:`refine` polishes one by least squares over all poses
at once. Residuals are reported per pose where the tracker measures: the marker's pose the
solution predicts minus the one seen (mm, deg). Since the image-to-probe calibration is
relative to the same marker, ``E_xi_P . P_xi_I`` then maps the image to the end-effector.

:func:`simulate` makes robot + tracker data with a known X for the tests and the benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from niuts_daemon.calibration.phantom import CalibrationError

METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
MIN_POSES = 3


def rotation(axis: np.ndarray | list[float], angle_rad: float) -> np.ndarray:
    """Rotation matrix about ``axis`` (need not be unit) by ``angle_rad``."""
    v = np.asarray(axis, float)
    v = v / np.linalg.norm(v) * angle_rad
    r, _ = cv2.Rodrigues(v.reshape(3, 1))
    return r


def rotation_angle_deg(r: np.ndarray) -> float:
    """The angle (deg) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r[:3, :3]) - 1) / 2, -1.0, 1.0))))


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm) between two rigid transforms."""
    d = np.linalg.inv(b) @ a
    return rotation_angle_deg(d), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def _rigid(m: np.ndarray, what: str, i: int) -> np.ndarray:
    m = np.asarray(m, float)
    if m.shape != (4, 4):
        raise CalibrationError(f"{what} pose {i}: expected a 4x4 matrix, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise CalibrationError(
            f"{what} pose {i}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)"
        )
    return m


@dataclass
class HandEye:
    """One solver's result: X = marker-to-end-effector, the tracker in the base, and per-pose residuals."""

    method: str
    marker_to_ee: np.ndarray
    tracker_to_base: np.ndarray
    residual_deg: np.ndarray
    residual_mm: np.ndarray

    def summary(self) -> dict:
        """JSON-ready summary."""
        return {
            "method": self.method,
            "marker_to_ee": self.marker_to_ee.tolist(),
            "tracker_to_base": self.tracker_to_base.tolist(),
            "residual_deg": {"mean": float(self.residual_deg.mean()), "max": float(self.residual_deg.max())},
            "residual_mm": {"mean": float(self.residual_mm.mean()), "max": float(self.residual_mm.max())},
        }


def solve(ee_to_base: np.ndarray, marker_to_tracker: np.ndarray, method: str = "tsai") -> HandEye:
    """Solve AX = XB with one of OpenCV's methods; the inputs are (n, 4, 4) matching poses."""
    if method not in METHODS:
        raise CalibrationError(f"hand-eye method {method!r}: choose one of {', '.join(METHODS)}")
    if len(ee_to_base) != len(marker_to_tracker):
        raise CalibrationError(
            f"hand-eye: {len(ee_to_base)} robot poses but {len(marker_to_tracker)} tracker poses; they must pair up"
        )
    if len(ee_to_base) < MIN_POSES:
        raise CalibrationError(f"hand-eye: {len(ee_to_base)} poses; at least {MIN_POSES} (better 15+) are needed")
    b_e = [_rigid(m, "robot", i) for i, m in enumerate(ee_to_base)]
    t_p = [_rigid(m, "tracker", i) for i, m in enumerate(marker_to_tracker)]
    p_t = [np.linalg.inv(m) for m in t_p]
    r, t = cv2.calibrateHandEye(
        [m[:3, :3] for m in b_e],
        [m[:3, 3] for m in b_e],
        [m[:3, :3] for m in p_t],
        [m[:3, 3] for m in p_t],
        method=METHODS[method],
    )
    x = np.eye(4)
    x[:3, :3], x[:3, 3] = r, t.ravel()
    if not np.all(np.isfinite(x)):
        raise CalibrationError(f"hand-eye ({method}): no solution; the poses need rotations about at least two axes")
    per_pose = np.array([be @ x @ pt for be, pt in zip(b_e, p_t, strict=True)])
    mean = per_pose.mean(axis=0)
    u, _, vt = np.linalg.svd(mean[:3, :3])
    b_t = np.eye(4)
    b_t[:3, :3] = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    b_t[:3, 3] = mean[:3, 3]
    return _result(method, x, b_t, np.asarray(b_e), np.asarray(t_p))


def _result(method: str, x: np.ndarray, b_t: np.ndarray, b_e: np.ndarray, t_p: np.ndarray) -> HandEye:
    # residuals where the tracker measures: the marker pose the solution predicts against the one seen
    pred = np.linalg.inv(b_t) @ b_e @ x
    res = np.array([pose_error(p, m) for p, m in zip(pred, t_p, strict=True)])
    return HandEye(method, x, b_t, res[:, 0], res[:, 1])


def _residuals(params: np.ndarray, b_e: np.ndarray, t_p: np.ndarray, lever_mm: float) -> np.ndarray:
    # in the tracker's frame, where its noise is: predicted minus measured marker pose
    x, b_t = _from_params(params)
    pred = np.linalg.inv(b_t) @ b_e @ x
    out = np.empty((len(pred), 6))
    for i, (m, meas) in enumerate(zip(pred, t_p, strict=True)):
        v, _ = cv2.Rodrigues(meas[:3, :3].T @ m[:3, :3])
        out[i, :3] = v.ravel() * lever_mm
        out[i, 3:] = m[:3, 3] - meas[:3, 3]
    return out.ravel()


def _from_params(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mats = []
    for k in (0, 6):
        m = np.eye(4)
        m[:3, :3], _ = cv2.Rodrigues(p[k : k + 3].reshape(3, 1))
        m[:3, 3] = p[k + 3 : k + 6]
        mats.append(m)
    return mats[0], mats[1]


def _to_params(x: np.ndarray, b_t: np.ndarray) -> np.ndarray:
    return np.concatenate(
        [cv2.Rodrigues(x[:3, :3])[0].ravel(), x[:3, 3], cv2.Rodrigues(b_t[:3, :3])[0].ravel(), b_t[:3, 3]]
    )


def refine(start: HandEye, ee_to_base: np.ndarray, marker_to_tracker: np.ndarray, lever_mm: float = 57.3) -> HandEye:
    """Gauss-Newton on X and the tracker's pose together, from a closed-form start.

    Least squares over all poses at once of what the tracker should have seen minus what it saw:
    the marker's position (mm) and its orientation (rotation vector times ``lever_mm``, so 1 deg
    weighs as 1 mm by default).
    """
    b_e = np.asarray(ee_to_base, float)
    t_p = np.asarray(marker_to_tracker, float)
    p = _to_params(start.marker_to_ee, start.tracker_to_base)
    for _ in range(20):
        r = _residuals(p, b_e, t_p, lever_mm)
        jac = np.empty((r.size, p.size))
        for k in range(p.size):
            dp = np.zeros_like(p)
            dp[k] = 1e-6
            jac[:, k] = (_residuals(p + dp, b_e, t_p, lever_mm) - r) / 1e-6
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        p = p + step
        if np.abs(step).max() < 1e-10:
            break
    x, b_t = _from_params(p)
    return _result(f"{start.method}+refined", x, b_t, b_e, t_p)


def solve_registered(ee_to_base: np.ndarray, marker_to_tracker: np.ndarray, tracker_to_base: np.ndarray) -> HandEye:
    """X with the tracker registered to the base (``B_xi_T`` known): X_i = inv(B_xi_E,i) . B_xi_T . T_xi_P,i per
    pose, averaged (the rotation as the nearest rotation to the mean matrix).

    AX = XB needs rotations about two axes; a Cartesian stage has none, and then only X's
    rotation follows from the poses. With the tracker's pose in the base known (registered by
    touching the base's fiducials) every pose gives X directly, translations alone suffice.
    """
    if len(ee_to_base) != len(marker_to_tracker):
        raise CalibrationError(
            f"hand-eye: {len(ee_to_base)} robot poses but {len(marker_to_tracker)} tracker poses; they must pair up"
        )
    if len(ee_to_base) < MIN_POSES:
        raise CalibrationError(f"hand-eye: {len(ee_to_base)} poses; at least {MIN_POSES} (better 15+) are needed")
    b_e = np.asarray([_rigid(m, "robot", i) for i, m in enumerate(ee_to_base)])
    t_p = np.asarray([_rigid(m, "tracker", i) for i, m in enumerate(marker_to_tracker)])
    b_t = _rigid(tracker_to_base, "tracker_to_base", 0)
    per_pose = np.linalg.inv(b_e) @ b_t @ t_p
    mean = per_pose.mean(axis=0)
    u, _, vt = np.linalg.svd(mean[:3, :3])
    x = np.eye(4)
    x[:3, :3] = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    x[:3, 3] = mean[:3, 3]
    return _result("registered tracker", x, b_t, b_e, t_p)


def solve_all(ee_to_base: np.ndarray, marker_to_tracker: np.ndarray) -> dict[str, HandEye]:
    """Every OpenCV method on the same data, and the joint least-squares refinement of Daniilidis's result."""
    out = {m: solve(ee_to_base, marker_to_tracker, m) for m in METHODS}
    out["refined"] = refine(out["daniilidis"], ee_to_base, marker_to_tracker)
    return out


def perturb(m: np.ndarray, rng: np.random.Generator, noise_mm: float, noise_deg: float) -> np.ndarray:
    """A rigid transform disturbed by a random rotation (angle ~ N(0, noise_deg) about a random axis) and N(0, noise_mm) per axis."""
    out = m.copy()
    if noise_deg > 0:
        out[:3, :3] = rotation(rng.normal(0, 1, 3), np.radians(rng.normal(0, noise_deg))) @ m[:3, :3]
    out[:3, 3] = m[:3, 3] + rng.normal(0, noise_mm, 3)
    return out


def simulate(
    n: int,
    rng: np.random.Generator,
    marker_to_ee: np.ndarray,
    tracker_to_base: np.ndarray,
    noise_mm: float = 0.0,
    noise_deg: float = 0.0,
    max_rotation_deg: float = 30.0,
    reach_mm: float = 60.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` robot poses (ee_to_base) spread over +-reach and up to ``max_rotation_deg`` about random axes, and
    what the tracker sees (marker_to_tracker), with observation noise on the tracker side."""
    b_e = np.zeros((n, 4, 4))
    t_p = np.zeros((n, 4, 4))
    t_b = np.linalg.inv(tracker_to_base)
    for i in range(n):
        m = np.eye(4)
        m[:3, :3] = rotation(rng.normal(0, 1, 3), np.radians(rng.uniform(-max_rotation_deg, max_rotation_deg)))
        m[:3, 3] = [0.0, 0.0, 300.0] + rng.uniform(-reach_mm, reach_mm, 3)
        b_e[i] = m
        t_p[i] = perturb(t_b @ m @ marker_to_ee, rng, noise_mm, noise_deg)
    return b_e, t_p
