"""The speckle-field renderer: the same image as the scatterers' where they must agree, tissue
that moves as the room's ground truth says, the noise factors, and the choice by configuration."""

from __future__ import annotations

import multiprocessing
import threading
import time
import tomllib

import numpy as np
import pytest

from niuts_daemon.config import NoiseConfig, parse_config
from niuts_daemon.errors import ConfigError
from niuts_daemon.tracking import plain
from simroom.room import Room, render_worker
from simroom.scanner import PlaneScanner
from simroom.speckle import SpeckleFieldScanner
from tests.paths import DEFAULT_CONFIG

QUIET = NoiseConfig(nf1=0.0)


def cfg_with(**sim):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["sim"].update(sim)
    return parse_config(d)


@pytest.fixture(scope="module")
def rooms():
    """The same patient rendered both ways (breathing in x and z: the lateral plane's normal is x)."""
    sim = dict(breathing_pp_mm=[15.0, 3.0, 6.0], stone=True)
    return Room(cfg_with(renderer="speckle-field", **sim)), Room(cfg_with(renderer="scatterers", **sim))


def bilinear(img: np.ndarray, x: float, y: float) -> float:
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0
    a = img[y0 : y0 + 2, x0 : x0 + 2].astype(float)
    return float(a[0, 0] * (1 - fx) * (1 - fy) + a[0, 1] * fx * (1 - fy) + a[1, 0] * (1 - fx) * fy + a[1, 1] * fx * fy)


def test_the_configuration_picks_the_renderer():
    assert all(isinstance(s, SpeckleFieldScanner) for s in Room(cfg_with()).scanners)  # config.toml's default
    slow = Room(cfg_with(renderer="scatterers")).scanners[0]
    assert isinstance(slow, PlaneScanner) and not isinstance(slow, SpeckleFieldScanner)
    with pytest.raises(ConfigError, match="sim.renderer"):
        cfg_with(renderer="raytrace")


def test_at_home_and_at_rest_it_is_the_scatterers_image(rooms):
    """Displacement 0, plane at home: the field's middle layer is exactly what the scatterer
    renderer forms, so the frames agree to the rounding of the 8-bit output (but for a border
    of the point-spread function's width, where the field also has the tissue beyond the image)."""
    fast, slow = rooms
    for i in range(2):
        pose = fast.plane_poses()[i]
        a = fast.scanners[i].render(pose, np.zeros(3), 0.0, QUIET, fast.target0).astype(int)
        b = slow.scanners[i].render(pose, np.zeros(3), 0.0, QUIET, slow.target0).astype(int)
        inner = np.abs(a - b)[6:-6, 6:-6]
        assert inner.max() <= 1
        assert np.mean(inner > 0) < 0.1


@pytest.mark.parametrize("follow", [False, True])
def test_the_tissue_at_the_stone_follows_the_ground_truth(rooms, follow):
    """The pixel where the ground truth puts the tracked tissue point (the stone's centre)
    shows that tissue point of the field, to a fraction of a pixel and of a layer, with the
    robot at home or following the target (so the motion is in and out of each plane)."""
    room = rooms[0]
    for t in (0.0, 0.7, 1.3, 1.9, 2.6):
        d = room.breathing.displacement(t)
        truth = room.target_at(t)
        room.actual = room.home + (truth - room.target0 if follow else 0.0)  # the XYZ stage: joints = ee offset
        try:
            for i, sc in enumerate(room.scanners):
                pose = room.plane_poses()[i]
                u, v, e, _ = np.linalg.inv(pose) @ np.append(truth, 1.0)
                x, y = u / sc.su, v / sc.sv
                if follow:
                    assert abs(e) < 1e-6
                mu, mv, layer = sc.pixel_map(pose, d, t, QUIET)
                want = sc.field_coordinates(room.target0)[0]
                # off the plane (robot at home) the pixel shows the tissue beside the target along the normal
                want[2] -= e / sc.ELEV_STEP_MM
                got = (bilinear(mu, x, y), bilinear(mv, x, y), bilinear(layer, x, y))
                assert got == pytest.approx(tuple(want), abs=0.05)
        finally:
            room.actual = room.home.copy()


def test_every_pixel_shows_the_tissue_the_motion_model_puts_there(rooms):
    """Across the whole image, wall and kidney alike (where the motion weight changes fastest
    the inverse motion is hardest): the tissue point each pixel samples, moved by the
    phantom's own model, lands on that pixel: to a fifth of a pixel where the motion bends
    fastest (the coarse map's bilinear interpolation, 2.4 mm apart), 0.005 mm typically."""
    room = rooms[0]
    sc, pose = room.scanners[0], room.plane_poses()[0]
    d = np.array([22.0, 4.5, 9.0])  # the deepest inhale the breathing allows (1.5 x its amplitude)
    mu, mv, layer = sc.pixel_map(pose, d, 0.0, QUIET)
    ys, xs = np.mgrid[0 : sc.H : 7, 0 : sc.W : 7]
    fc = np.stack([mu[ys, xs], mv[ys, xs], layer[ys, xs]], axis=-1).reshape(-1, 3).astype(float)
    q = np.stack([(fc[:, 0] - sc.mu) * sc.su, (fc[:, 1] - sc.mv) * sc.sv, (fc[:, 2] - sc.kc) * sc.ELEV_STEP_MM], 1)
    p = q @ sc.rot0.T + sc.org0  # the material points, base frame at t = 0
    x = (pose @ np.stack([xs.ravel() * sc.su, ys.ravel() * sc.sv, 0 * xs.ravel(), 1 + 0 * xs.ravel()]))[:3].T
    inside = (fc[:, 0] > 0) & (fc[:, 0] < sc.tile_w - 1.01) & (fc[:, 1] > 0) & (fc[:, 1] < sc.tile_h - 1.01)
    assert inside.mean() > 0.99
    err = np.linalg.norm(room.phantom.position(p, d) - x, axis=1)[inside]
    assert err.max() < 0.06 and np.median(err) < 0.01


def test_a_template_at_the_stone_is_found_where_the_truth_says(rooms):
    """End to end in the image: the stone's template from the first frame, matched in later
    frames with the robot following a little behind, moves as the ground truth's projection
    to a fifth of a pixel (the scatterer renderer: the same to 0.01 px)."""
    room = rooms[0]
    tpls, start = [], []
    for sc, pose in zip(room.scanners, room.plane_poses(), strict=True):
        img = sc.render(pose, np.zeros(3), 0.0, QUIET, room.target0)
        tpls.append(plain.Template.from_roi(img, (168, 168, 64, 64)))
        u, v, _, _ = np.linalg.inv(pose) @ np.append(room.target0, 1.0)
        x, y, _ = plain.match(img, tpls[-1])
        start.append((x - u / sc.su, y - v / sc.sv))
    lag = np.array([0.6, -0.4, 0.3])  # the robot a little behind the target: the stone moves in the image
    try:
        for t in (0.5, 1.0, 1.5, 2.0):
            d = room.breathing.displacement(t)
            truth = room.target_at(t)
            room.actual = room.home + (truth - room.target0) - lag
            for i, sc in enumerate(room.scanners):
                pose = room.plane_poses()[i]
                img = sc.render(pose, d, t, QUIET, truth)
                u, v, _, _ = np.linalg.inv(pose) @ np.append(truth, 1.0)
                x, y, score = plain.match(img, tpls[i])
                assert score > 0.8
                assert x - u / sc.su == pytest.approx(start[i][0], abs=0.2)
                assert y - v / sc.sv == pytest.approx(start[i][1], abs=0.2)
    finally:
        room.actual = room.home.copy()


def test_following_the_default_patient_both_renderers_show_the_target_alike():
    """The service tests' patient (config.toml's: no stone, the tracked tissue at the focus) over
    a breath to deep inhale, the robot following with the lags and overshoots the servo leaves:
    in each plane the target's template (the daemon's ROI, from the first frame) is found at
    the same place in both renderers' frames, to a twentieth of a pixel (0.025 px measured), with
    the same score, and the frames correlate around it above 0.93 (0.95 measured). (The
    service tests' loss was not this: it was the render worker's stall, the test below.)"""
    fast, slow = Room(cfg_with(renderer="speckle-field")), Room(cfg_with(renderer="scatterers"))
    roi = (168, 168, 64, 64)
    tpls = [
        [
            plain.Template.from_roi(sc.render(pose, np.zeros(3), 0.0, QUIET), roi)
            for sc, pose in zip(r.scanners, r.plane_poses(), strict=True)
        ]
        for r in (fast, slow)
    ]
    for t, lag in ((0.6, 0.3), (1.0, 1.5), (1.7, 0.0), (1.7, -1.0), (2.4, 0.8), (3.2, -0.5)):
        d = fast.breathing.displacement(t)
        fast.actual = fast.home + (fast.target_at(t) - fast.target0) - lag
        for i in range(2):
            pose = fast.plane_poses()[i]
            a = fast.scanners[i].render(pose, d, t, QUIET)
            b = slow.scanners[i].render(pose, d, t, QUIET)
            xa, ya, sa = plain.match(a, tpls[0][i])
            xb, yb, sb = plain.match(b, tpls[1][i])
            assert (xa, ya) == pytest.approx((xb, yb), abs=0.05), (t, lag, i)
            # the score itself falls with the lag out of the plane (0.52 at 1.5 mm), alike in both
            assert sa == pytest.approx(sb, abs=0.02), (t, lag, i)
            near = (slice(120, 280), slice(120, 280))
            assert np.corrcoef(a[near].ravel(), b[near].ravel())[0, 1] > 0.93, (t, lag, i)


def test_the_image_model_is_the_scatterers_one(rooms):
    """Brightness, contrast, the stone's echo and shadow: the two renderers agree on a moving frame."""
    fast, slow = rooms
    t = 1.1
    d = fast.breathing.displacement(t)
    pose = fast.plane_poses()[0]
    a = fast.scanners[0].render(pose, d, t, NoiseConfig(), fast.target0).astype(float)
    b = slow.scanners[0].render(pose, d, t, NoiseConfig(), slow.target0).astype(float)
    assert a.mean() == pytest.approx(b.mean(), rel=0.05)
    assert a.std() == pytest.approx(b.std(), rel=0.08)
    # the stone where the truth puts it: bright over a dark column
    u, v, _, _ = np.linalg.inv(pose) @ np.append(fast.target_at(t), 1.0)
    x, y = int(round(u / 0.3)), int(round(v / 0.3))
    for img in (a, b):
        assert img[y - 5 : y + 5, x - 5 : x + 5].mean() > 1.4 * img[y - 5 : y + 5, x - 80 : x - 70].mean()
        assert img[y + 30 : y + 90, x - 5 : x + 5].mean() < 0.6 * img[y + 30 : y + 90, x - 80 : x - 70].mean()


def test_out_of_plane_motion_decorrelates_the_speckle(rooms):
    """The lateral plane at home while the tissue moves along its normal: the speckle changes
    as the elevation beam sweeps new tissue (to 2.6 mm FWHM at its focus)."""
    room = rooms[0]
    sc, pose = room.scanners[1], room.plane_poses()[1]
    roi = (slice(170, 230), slice(150, 250))  # around the focus depth, where the beam is narrowest
    a = sc.render(pose, np.zeros(3), 0.0, QUIET)[roi].astype(float).ravel()

    def corr(dx: float) -> float:
        b = sc.render(pose, np.array([dx, 0.0, 0.0]), 0.0, QUIET)[roi].astype(float).ravel()
        return float(np.corrcoef(a, b)[0, 1])

    assert corr(0.25) > 0.9
    assert corr(4.0) < 0.5


def test_nf3_changes_the_texture_but_not_the_anatomy(rooms):
    room = rooms[0]
    sc, pose = room.scanners[0], room.plane_poses()[0]
    a = sc.render(pose, np.zeros(3), 0.0, NoiseConfig(nf1=0.0, nf3=1.0)).astype(float)
    b = sc.render(pose, np.zeros(3), 0.7, NoiseConfig(nf1=0.0, nf3=1.0)).astype(float)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] < 0.8
    # the anatomy stays: the image smoothed over 5 mm changes little
    sa, sb = (img.reshape(20, 15, 20, 20).mean(axis=(1, 3)) for img in (a, b))
    assert np.corrcoef(sa.ravel(), sb.ravel())[0, 1] > 0.8


def test_layers_built_in_any_order_give_the_same_frame():
    cfg = cfg_with(breathing_pp_mm=[15.0, 3.0, 6.0], renderer="speckle-field")
    lazy, eager = Room(cfg).scanners[1], Room(cfg).scanners[1]
    eager.build_all()
    assert eager.built.all() and not lazy.built.all()
    pose = Room(cfg, world=False).plane_poses()[1]
    d = np.array([12.0, 1.0, 4.0])
    np.testing.assert_array_equal(lazy.render(pose, d, 0.0, QUIET), eager.render(pose, d, 0.0, QUIET))
    assert not eager.build_next()


def test_the_render_worker_never_builds_a_layer_once_ready(monkeypatch):
    """The renderer's process loop (run here in a thread) has every layer built before it reports
    ready, so no frame ever waits for one: it answers requests for the poses following
    produces (the robot carried with the target to deep inhale, the lateral plane's tissue
    swept 16 mm along its normal) with the room's own frames and builds nothing after "ready",
    neither in a frame nor while it waits. (The lazy building this replaces made the frame 1 s
    into following build 18 layers of the lateral plane: frames stopped for 0.86 s, the target
    moved 11 mm, and the service tests lost it in both planes, correlation 0.95 -> 0.37.)"""
    built: list[int] = []
    build = SpeckleFieldScanner.build_layer

    def counting(self: SpeckleFieldScanner, k: int) -> None:
        if not self.built[k] and threading.current_thread() is worker:  # the worker's, not the reference's
            built.append(k)
        build(self, k)

    monkeypatch.setattr(SpeckleFieldScanner, "build_layer", counting)
    cfg = cfg_with(noise={"nf1": 0.0}, renderer="speckle-field")
    mine, theirs = multiprocessing.Pipe()
    worker: threading.Thread = threading.Thread(target=render_worker, args=(cfg.model_dump_json(), theirs), daemon=True)
    worker.start()
    try:
        assert mine.poll(120) and mine.recv() == ("ready",)
        n_ready = len(built)
        ref = Room(cfg)
        for sc in ref.scanners:
            assert isinstance(sc, SpeckleFieldScanner)
            sc.build_all()
        for t, lag in ((0.3, 0.0), (1.0, 0.5), (1.7, 0.0), (1.7, 2.0), (2.6, -1.0)):
            q = list(ref.home + (ref.target_at(t) - ref.target0) - lag)
            mine.send(("render", t, 123.0, q))
            assert mine.poll(30)
            kind, t_cap, target, frames = mine.recv()
            ref.actual = np.asarray(q)
            want_target, want = ref.render(t)
            assert kind == "frames" and t_cap == 123.0
            assert target == pytest.approx(tuple(want_target))
            for a, b in zip(frames, want, strict=True):
                np.testing.assert_array_equal(a, b)
            time.sleep(0.2)  # idle time: the lazy worker built layers in it (and delayed the next frame)
        assert len(built) == n_ready, f"layers built after ready: {built[n_ready:]}"
    finally:
        mine.send(None)
        worker.join(timeout=30)
    assert not worker.is_alive()
