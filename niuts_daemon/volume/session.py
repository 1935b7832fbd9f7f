"""Tracked frames from a session recording (``niuts ctl record``, HDF5): the robot's own scan.

A session holds each plane's frames with their times (``/frames/P``, ``P_t``), every cycle's
joint values (``/cycles``: ``t``, ``q_0``..) and the configuration it ran with. Each frame is
placed with the joints interpolated to its time, through the calibration chain of the breast
paper's eq. 5-7: ``B_xi_U = B_xi_E(q) . E_xi_P . P_xi_I . I_xi_U`` (forward kinematics, the
hand-eye ``probe_to_ee``, the plane's ``image_to_probe``, its pixel size). The reference frame
of the volume is then the robot base.

The frames' times are their capture times (the recorder stamps them so), and the joints, read
every cycle, are interpolated to them: the pose each frame was taken with, not its cycle's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from niuts_daemon.errors import FrameError
from niuts_daemon.volume.reconstruct import TrackedFrame


def frames_from_session(path: str | Path, plane: str) -> list[TrackedFrame]:
    """One plane's frames with their ImageToReference (= pixel to robot base) matrices."""
    import h5py

    from niuts_daemon.config import Config
    from niuts_daemon.robot import chain, kinematics

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise FrameError(str(path), f"cannot open the session recording: {exc}") from None
    with f:
        try:
            cfg = Config.model_validate_json(f.attrs["config"])
        except (KeyError, ValueError) as exc:
            raise FrameError(str(path), f"the recording's configuration does not validate: {exc}") from None
        names = [p.name for p in cfg.imaging.planes]
        if plane not in names:
            raise FrameError(str(path), f"no plane {plane!r} (the session has {', '.join(names)})")
        if "frames" not in f or plane not in f["frames"]:
            raise FrameError(str(path), f"the session recorded no frames of plane {plane!r}")
        images = f["frames"][plane][()]
        t_frames = f["frames"][f"{plane}_t"][()]
        cyc = f["cycles"]
        t = cyc["t"][()]
        n_joints = len(cfg.robot.joints)
        q = np.stack([cyc[f"q_{k}"][()] for k in range(n_joints)], axis=1)
    ok = np.all(np.isfinite(q), axis=1) & np.isfinite(t)
    if ok.sum() < 2:
        raise FrameError(str(path), "fewer than two cycles with joint values: no poses to interpolate")
    t, q = t[ok], q[ok]
    order = np.argsort(t)
    t, q = t[order], q[order]
    k = names.index(plane)
    sx, sy = cfg.imaging.planes[k].spacing_mm
    pix_to_ee = chain.image_to_ee(cfg, k) @ np.diag([sx, sy, 1.0, 1.0])
    kin = kinematics.build(cfg.robot)
    out = []
    for img, tf in zip(images, t_frames, strict=True):
        if not t[0] <= tf <= t[-1]:
            continue  # no joint values on both sides: the pose would be a guess
        qf = np.array([np.interp(tf, t, q[:, j]) for j in range(n_joints)])
        out.append(TrackedFrame(np.asarray(img), {("Image", "Reference"): kin.forward(qf) @ pix_to_ee}))
    if not out:
        raise FrameError(str(path), f"no frame of plane {plane!r} lies within the recorded joint values")
    return out
