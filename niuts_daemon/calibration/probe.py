"""N-wire probe calibration: the image-to-probe transform ``P_xi_I`` (breast paper eq. 5) from tracked images.

Per segmented frame and N: the ratio of the three dots places the middle wire's point in the
phantom (:meth:`NWire.middle_point`); the tracker's poses carry it into the probe frame,
``Probe <- Reference <- Phantom`` (``inv(ReferenceToTracker) . ProbeToTracker`` is
ProbeToReference). Each probe coordinate is then a linear function of the middle dot's pixel
(x, y): three least-squares fits (one per row of the matrix, so each image axis gets its own
scale and the axes need not be exactly orthogonal), each refitted without the equations whose
residual is more than 3 standard deviations off the mean until none is (as PLUS's
``LSQRMinimize``). The z column is the normal of the image plane scaled to the mean pixel size,
so the matrix is invertible and maps pixels to mm exactly as PLUS's ImageToProbe.

Errors, on the calibration and on a separate validation sequence:

* ``3d``: distance (mm) between the middle dot mapped by the matrix and the middle wire's point
  from the N geometry (PLUS's "OPE"); mean and standard deviation over the best 95 % (PLUS's
  ``ErrorConfidenceLevel``), and over all;
* ``wire_3d``: distance (mm) of every dot mapped into the phantom to its own wire's line;
* ``2d``: per wire, the dot minus where the wire crosses the image plane (px), mean and std.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.imaging.plus import Sequence
from niuts_daemon.calibration.phantom import CalibrationError, Phantom
from niuts_daemon.calibration.segmentation import segment_frame

OUTLIER_SIGMA = 3.0
MIN_EQUATIONS = 8
MIN_FRAMES = 10
CONFIDENCE = 0.95


@dataclass
class Observations:
    """Segmented, labelled dots of a sequence with the probe's pose in the phantom for each frame."""

    frames: np.ndarray  # (F,) frame indices in the sequence
    dots: np.ndarray  # (F, N, 3, 2) px, wire order
    probe_to_phantom: np.ndarray  # (F, 4, 4)
    middle_probe: np.ndarray  # (F, N, 3) mm, the middle wire's point in the probe frame
    tried: int = 0  # frames with a valid pose


def segment_sequence(
    seq: Sequence, phantom: Phantom, orders: tuple[bool, ...] = (True,)
) -> dict[bool, dict[int, np.ndarray]]:
    """Segment every frame with a valid probe and reference pose, per line order: frame index -> (N, 3, 2) dots."""
    _, ok = probe_to_reference(seq)
    out: dict[bool, dict[int, np.ndarray]] = {o: {} for o in orders}
    for i in np.flatnonzero(ok):
        for o, r in segment_frame(seq.frames[i], phantom, orders).items():
            if r is not None:
                out[o][int(i)] = r
    return out


def probe_to_reference(seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Per frame ProbeToReference = inv(ReferenceToTracker) . ProbeToTracker, and which frames have both poses."""
    try:
        p2t, ok_p = seq.transform("ProbeToTrackerTransform")
        r2t, ok_r = seq.transform("ReferenceToTrackerTransform")
    except Exception as exc:
        raise CalibrationError(f"{seq.path}: {exc}") from None
    ok = ok_p & ok_r
    if not ok.any():
        raise CalibrationError(
            f"{seq.path}: no frame has both ProbeToTrackerTransform and ReferenceToTrackerTransform with status OK"
        )
    out = np.full_like(p2t, np.nan)
    out[ok] = np.linalg.inv(r2t[ok]) @ p2t[ok]
    return out, ok


def observations(
    seq: Sequence, phantom: Phantom, segmented: dict[int, np.ndarray], wire1_right: bool = True
) -> Observations:
    """Label the segmented dots (wire 1 at the right or left end of each line) and place the middle points."""
    p2r, ok = probe_to_reference(seq)
    idx = sorted(i for i in segmented if ok[i])
    n = len(phantom.nwires)
    dots = np.zeros((len(idx), n, 3, 2))
    p2ph = np.zeros((len(idx), 4, 4))
    mid = np.zeros((len(idx), n, 3))
    ref_to_phantom = np.linalg.inv(phantom.phantom_to_reference)
    for f, i in enumerate(idx):
        d = segmented[i][:, ::-1, :] if wire1_right else segmented[i]
        dots[f] = d
        p2ph[f] = ref_to_phantom @ p2r[i]
        ph2p = np.linalg.inv(p2ph[f])
        for k, nw in enumerate(phantom.nwires):
            alpha = np.linalg.norm(d[k, 1] - d[k, 0]) / np.linalg.norm(d[k, 2] - d[k, 0])
            m = nw.middle_point(float(alpha))
            mid[f, k] = (ph2p @ np.append(m, 1.0))[:3]
    return Observations(np.array(idx, dtype=int), dots, p2ph, mid, int(ok.sum()))


def _robust_row(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = np.ones(len(b), dtype=bool)
    while True:
        x, *_ = np.linalg.lstsq(a[keep], b[keep], rcond=None)
        r = a[keep] @ x - b[keep]
        mean, std = r.mean(), r.std()
        bad = np.abs(r - mean) >= OUTLIER_SIGMA * std if std > 0 else np.zeros(len(r), bool)
        if not bad.any():
            return x, keep
        if keep.sum() - bad.sum() <= MIN_EQUATIONS:
            raise CalibrationError(f"outlier rejection left {keep.sum() - bad.sum()} equations; too few to calibrate")
        where = np.flatnonzero(keep)
        keep[where[bad]] = False


def solve_image_to_probe(obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """ImageToProbe (4x4, px -> mm) from the middle dots, and the (F, N) mask of equations kept in every row."""
    f, n = obs.dots.shape[:2]
    if f < MIN_FRAMES:
        raise CalibrationError(f"{f} segmented frames; at least {MIN_FRAMES} are needed to calibrate")
    px = obs.dots[:, :, 1, :].reshape(-1, 2)
    a = np.column_stack([px, np.ones(len(px))])
    b = obs.middle_probe.reshape(-1, 3)
    m = np.eye(4)
    kept = np.ones(len(px), dtype=bool)
    for row in range(3):
        x, keep = _robust_row(a, b[:, row])
        m[row, 0], m[row, 1], m[row, 3] = x
        kept &= keep
    xs, ys = m[:3, 0], m[:3, 1]
    z = np.cross(xs, ys)
    m[:3, 2] = z / np.linalg.norm(z) * (np.linalg.norm(xs) + np.linalg.norm(ys)) / 2.0
    return m, kept.reshape(f, n)


@dataclass
class Stats:
    """Mean and standard deviation of an error, over the best 95 % and over all, with the count."""

    mean: float
    std: float
    mean_all: float
    std_all: float
    max: float
    n: int

    def as_dict(self) -> dict[str, float]:
        """JSON-ready."""
        return {
            "mean": self.mean,
            "std": self.std,
            "mean_all": self.mean_all,
            "std_all": self.std_all,
            "max": self.max,
            "n": self.n,
        }


def stats(values: np.ndarray, confidence: float = CONFIDENCE) -> Stats:
    """PLUS's error statistics: mean and std of the smallest ``confidence`` fraction, plus the plain ones."""
    v = np.sort(np.asarray(values, dtype=float).ravel())
    if v.size == 0:
        return Stats(*(float("nan"),) * 5, 0)
    k = max(1, int(np.floor(v.size * confidence + 0.5)))
    best = v[:k]
    return Stats(float(best.mean()), float(best.std()), float(v.mean()), float(v.std()), float(v[-1]), int(v.size))


def errors_3d(obs: Observations, m: np.ndarray) -> np.ndarray:
    """(F, N) distance (mm) between each mapped middle dot and its middle wire point."""
    px = obs.dots[:, :, 1, :]
    h = np.concatenate([px, np.zeros(px.shape[:2] + (1,)), np.ones(px.shape[:2] + (1,))], axis=-1)
    mapped = h @ m.T
    return np.linalg.norm(mapped[..., :3] - obs.middle_probe, axis=-1)


def _wires(phantom: Phantom) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(w.front, w.back) for nw in phantom.nwires for w in nw.wires]


def wire_distances(obs: Observations, m: np.ndarray, phantom: Phantom) -> np.ndarray:
    """(F, 3N) distance (mm) of every dot mapped into the phantom to its own wire's line."""
    f = len(obs.frames)
    px = obs.dots.reshape(f, -1, 2)
    h = np.concatenate([px, np.zeros((f, px.shape[1], 1)), np.ones((f, px.shape[1], 1))], axis=-1)
    out = np.zeros((f, px.shape[1]))
    for j, (a0, a1) in enumerate(_wires(phantom)):
        u = (a1 - a0) / np.linalg.norm(a1 - a0)
        pts = np.einsum("fij,fj->fi", obs.probe_to_phantom @ m, h[:, j])[:, :3]
        v = pts - a0
        out[:, j] = np.linalg.norm(v - np.outer(v @ u, u), axis=1)
    return out


def errors_2d(obs: Observations, m: np.ndarray, phantom: Phantom) -> np.ndarray:
    """(F, 3N, 2) dot minus where its wire crosses the image plane (px)."""
    f = len(obs.frames)
    px = obs.dots.reshape(f, -1, 2)
    out = np.full(px.shape, np.nan)
    ph2img = np.linalg.inv(m) @ np.linalg.inv(obs.probe_to_phantom)
    for j, (a0, a1) in enumerate(_wires(phantom)):
        p0 = ph2img @ np.append(a0, 1.0)
        p1 = ph2img @ np.append(a1, 1.0)
        dz = p1[:, 2] - p0[:, 2]
        good = np.abs(dz) > 1e-12
        t = np.where(good, -p0[:, 2] / np.where(good, dz, 1.0), np.nan)
        cross = p0[:, :2] + t[:, None] * (p1[:, :2] - p0[:, :2])
        out[:, j] = px[:, j] - cross
    return out


@dataclass
class Fit:
    """One labelling's fit: the matrix, the observations and the equations kept."""

    image_to_probe: np.ndarray
    obs: Observations
    kept: np.ndarray
    top_first: bool
    wire1_right: bool


def fit(seq: Sequence, phantom: Phantom, segmented: dict[int, np.ndarray], top_first: bool, wire1_right: bool) -> Fit:
    """Calibrate with one labelling."""
    obs = observations(seq, phantom, segmented, wire1_right)
    m, kept = solve_image_to_probe(obs)
    return Fit(m, obs, kept, top_first, wire1_right)
