"""A robot scan from a session recording: frames placed with joints interpolated to their times."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from niuts_daemon.config import load_config
from niuts_daemon.errors import FrameError
from niuts_daemon.planning.phantom import Ellipsoid, dice, voxel_centers
from niuts_daemon.volume.io import read_volume
from niuts_daemon.volume.session import frames_from_session

LESION = Ellipsoid((3.0, 1.0, 40.0), (6.0, 4.0, 5.0), yaw_deg=30.0)
SPEED = 5.0  # mm/s along base y


def _session(path, rng):
    """A session of the XYZ stage scanning Y from -8 to 8 mm; frames 13 ms after each cycle."""
    cfg = json.loads(load_config(None).model_dump_json())
    assert cfg["robot"]["model"] == "xyz_stage"
    cfg["imaging"]["probe_to_ee"] = np.eye(4).tolist()
    plane = cfg["imaging"]["planes"][0]
    plane["image_to_probe"] = [[1, 0, 0, -20], [0, 0, -1, 0], [0, 1, 0, 20], [0, 0, 0, 1]]
    plane["spacing_mm"] = [0.25, 0.25]
    h, w = 120, 160
    t_cyc = np.arange(0, 16 / SPEED + 1e-9, 1 / 30)
    y = -8 + SPEED * t_cyc
    t_frm = t_cyc[:-1] + 0.013
    frames = np.zeros((len(t_frm), h, w), np.uint8)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    for n, tf in enumerate(t_frm):
        # written out independently of the chain: u -> x from -20 mm, v -> z from 20 mm, the plane at y(t)
        pts = np.stack([-20 + 0.25 * u, np.full(u.shape, -8 + SPEED * tf), 20 + 0.25 * v], axis=-1)
        grey = np.where(LESION.inside(pts), 40.0, 140.0) * rng.uniform(0.8, 1.2, u.shape)
        frames[n] = np.clip(grey, 0, 255)
    with h5py.File(path, "w") as f:
        f.attrs["config"] = json.dumps(cfg)
        f.attrs["planes"] = json.dumps([p["name"] for p in cfg["imaging"]["planes"]])
        g = f.create_group("cycles")
        g["t"] = 1000.0 + t_cyc
        g["q_0"], g["q_1"], g["q_2"] = np.zeros_like(t_cyc), y, np.zeros_like(t_cyc)
        fr = f.create_group("frames")
        fr[plane["name"]] = frames
        fr[plane["name"] + "_t"] = 1000.0 + t_frm
    return plane["name"]


def test_session_scan_reconstructs_the_lesion_where_it_is(tmp_path, niuts):
    name = _session(tmp_path / "s.h5", np.random.default_rng(0))
    frames = frames_from_session(tmp_path / "s.h5", name)
    m = frames[10].transforms[("Image", "Reference")]
    # pixel (0, 0) of frame 10 is at (-20, y(t), 20) with y interpolated to the frame's time
    assert np.allclose(m @ [0, 0, 0, 1], [-20, -8 + SPEED * (10 / 30 + 0.013), 20, 1], atol=1e-9)
    out = tmp_path / "v.nrrd"
    cmd = ["volume", "build", "--session", tmp_path / "s.h5"]
    r = niuts(*cmd, "--plane", name, "--out", out, "--fill-holes")
    assert r.returncode == 0, r.stderr
    vol = read_volume(out)
    truth = LESION.inside(voxel_centers(vol))
    dark = (vol.data > 0) & (vol.data < 90)  # scanned (not empty) and lesion-dark
    assert dice(dark, truth) >= 0.85
    bad = niuts(*cmd, "--plane", "nope", "--out", out)
    assert bad.returncode == 2 and "no plane 'nope'" in bad.stderr


def test_session_without_frames_is_a_clear_error(tmp_path):
    name = _session(tmp_path / "s.h5", np.random.default_rng(1))
    with h5py.File(tmp_path / "s.h5", "a") as f:
        del f["frames"]
    with pytest.raises(FrameError, match=f"no frames of plane '{name}'"):
        frames_from_session(tmp_path / "s.h5", name)
