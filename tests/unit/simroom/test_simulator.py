"""The simulated patient and scanner: geometry, ground truth, each noise factor, recording."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from drivers.imaging.health import FrameHealth
from drivers.imaging.recording import open_recording
from niuts_daemon.config import NoiseConfig, load_config, parse_config
from niuts_daemon.tracking import plain
from simroom.room import Room, noise_at
from tests.paths import DEFAULT_CONFIG, REPO


def cfg_with(**sim):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["sim"].update(sim)
    return parse_config(d)


@pytest.fixture(scope="module")
def room():
    return Room(load_config(DEFAULT_CONFIG))


def render(room, plane, t, **levels):
    d = room.breathing.displacement(t)
    focus = room.target0
    return room.scanners[plane].render(room.plane_poses()[plane], d, t, NoiseConfig(**levels), focus)


def test_frames_are_8_bit_of_the_configured_size_and_show_tissue(room):
    for i, p in enumerate(room.cfg.imaging.planes):
        img = render(room, i, 0.0)
        assert img.shape == (p.height_px, p.width_px) and img.dtype == np.uint8
        assert 60 < img.mean() < 180 and img.std() > 20
        assert FrameHealth("x")._classify(type("F", (), {"image": img, "t_capture": 0.0, "seq": 0})())[0] is None


def test_the_image_moves_with_the_ground_truth():
    """A template cut at the target in frame 0 is found where the ground truth says
    (breathing in the centre plane only, so the speckle stays correlated)."""
    room = Room(cfg_with(breathing_pp_mm=[15.0, 0.0, 6.0]))
    img0 = render(room, 0, 0.0, nf1=0.0)
    tpl = plain.Template.from_roi(img0, (168, 168, 64, 64))
    for t in (0.4, 0.8, 1.2):
        img = render(room, 0, t, nf1=0.0)
        target = room.target_at(t)
        pose = room.plane_poses()[0]
        u, v, e, _ = np.linalg.inv(pose) @ np.append(target, 1.0)
        x, y, s = plain.match(img, tpl)
        assert abs(e) < 1.1  # only the slow baseline drift leaves the plane
        assert s > 0.6
        assert (x + 31.5) * 0.3 == pytest.approx(u, abs=0.3)
        assert (y + 31.5) * 0.3 == pytest.approx(v, abs=0.3)


def test_frames_differ_from_frame_to_frame_only_through_motion_and_noise(room):
    a, b = render(room, 0, 1.0, nf1=0.0), render(room, 0, 1.0, nf1=0.0)
    np.testing.assert_array_equal(a, b)  # deterministic without thermal noise
    c = render(room, 0, 1.0, nf1=0.3)
    assert not np.array_equal(a, c)


def test_nf6_contact_loss_leaves_only_the_noise_floor(room):
    normal = render(room, 0, 0.0)
    lost = render(room, 0, 0.0, nf6=1.0)
    half = render(room, 0, 0.0, nf6=0.5)
    assert lost.mean() < 0.25 * normal.mean()
    assert half[:, :180].mean() < 0.25 * normal.mean() and half[:, 240:].mean() > 0.8 * normal[:, 240:].mean()
    tpl = plain.Template.from_roi(normal, (168, 168, 64, 64))
    assert plain.match(lost, tpl)[2] < 0.3  # the correlation drop is what trips the interlock


def test_nf5_blur_removes_lateral_detail(room):
    sharp = render(room, 0, 0.0, nf1=0.0).astype(float)
    blurred = render(room, 0, 0.0, nf1=0.0, nf5=1.0).astype(float)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.6 * np.abs(np.diff(sharp, axis=1)).mean()


def test_nf4_bubbles_are_bright_spots_near_the_focus(room):
    base = render(room, 0, 0.0, nf1=0.0)
    bub = render(room, 0, 0.0, nf1=0.0, nf4=1.0)
    near = (slice(150, 250), slice(150, 250))
    far = (slice(0, 80), slice(0, 80))
    assert (bub[near] >= 250).sum() > (base[near] >= 250).sum() + 30
    np.testing.assert_array_equal(bub[far], base[far])


def test_nf3_changes_the_texture_over_time(room):
    def corr(a, b):
        a, b = a.astype(float).ravel(), b.astype(float).ravel()
        return np.corrcoef(a, b)[0, 1]

    still = [render(room, 0, t, nf1=0.0, nf3=0.0) for t in (0.0, 1.0)]
    # freeze the breathing so only NF3 acts
    d0 = room.breathing.displacement(0.0)
    sc, pose = room.scanners[0], room.plane_poses()[0]
    a = sc.render(pose, d0, 0.0, NoiseConfig(nf1=0.0, nf3=1.0))
    b = sc.render(pose, d0, 0.7, NoiseConfig(nf1=0.0, nf3=1.0))
    assert corr(a, b) < 0.8
    assert corr(still[0], sc.render(pose, d0, 0.7, NoiseConfig(nf1=0.0))) > 0.99


def test_nf2_stone_casts_an_acoustic_shadow():
    room = Room(cfg_with(stone=True))
    img = room.scanners[0].render(room.plane_poses()[0], np.zeros(3), 0.0, NoiseConfig(nf1=0.0), room.target0)
    no = room.scanners[0].render(room.plane_poses()[0], np.zeros(3), 0.0, NoiseConfig(nf1=0.0, nf2=0.0), room.target0)
    # the stone at the focus pixel (200, 200): bright; the column below it: dark
    assert img[192:202, 195:205].mean() > 1.4 * img[192:202, 120:130].mean()
    below = (slice(230, 300), slice(195, 205))
    beside = (slice(230, 300), slice(120, 130))
    assert img[below].mean() < 0.6 * img[beside].mean()
    assert no[below].mean() > img[below].mean() + 20


def test_noise_events_override_the_standing_levels():
    cfg = cfg_with(events=[{"factor": "nf6", "start_s": 2.0, "duration_s": 1.0, "level": 1.0}])
    assert noise_at(cfg, 1.9).nf6 == 0.0 and noise_at(cfg, 2.5).nf6 == 1.0 and noise_at(cfg, 3.0).nf6 == 0.0


def test_sim_record_writes_videos_and_ground_truth(tmp_path):
    out = tmp_path / "seq"
    r = subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "sim", "record", "--seconds", "1", "--fps", "10", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == 10 and meta["fps"] == 10
    for p in meta["planes"]:
        rec = open_recording(out / p["file"])
        frames = list(rec.frames())
        assert len(frames) == 10 and frames[0][2].shape == (p["height_px"], p["width_px"])
    rows = (out / "truth.csv").read_text().splitlines()
    assert rows[0] == "frame,t_s,plane,u_px,v_px,elev_mm,x_mm,y_mm,z_mm" and len(rows) == 1 + 10 * 2
