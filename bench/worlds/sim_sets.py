"""Scoring sets from simulators: the project's own (simroom) and the PSF-convolution world.

Each renders a pre-operative and a live recording once; an ROI's truth is the material point
under its centre in the first pre-operative frame, moved as the simulator moves it.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import psf_world
from scoring import Roi, ScoringSet

from niuts_daemon.config import parse_config
from simroom.room import Room

REPO = Path(__file__).resolve().parents[2]

OWN = {
    "own_breath15_nf1-3": (
        "the project's simulator (simroom): 15 mm breathing, NF1 and NF3",
        dict(breathing_pp_mm=[15.0, 1.5, 6.0], noise=dict(nf1=0.15, nf3=0.3)),
    ),
    "own_breath25_nf1-6": (
        "the project's simulator: 25 mm at 3.5 s, NF1, NF3, NF5, 1 s contact loss, 3 s bubbles",
        dict(
            breathing_pp_mm=[25.0, 2.0, 8.0],
            breathing_period_s=3.5,
            noise=dict(nf1=0.2, nf3=0.3, nf5=0.2),
            events=[
                dict(factor="nf6", start_s=32.0, duration_s=1.0, level=1.0),
                dict(factor="nf4", start_s=36.0, duration_s=3.0, level=0.7),
            ],
        ),
    ),
}

PSF = {
    "psf_irregular": (
        "PSF-convolution world: irregular breathing (period and depth vary per cycle, drift), a stone "
        "with its shadow, a rib shadow, a sliding wall",
        psf_world.PsfOptions(seed=21),
    ),
    "psf_nf1-6": (
        "PSF-convolution world, harsh: deeper (22 px) irregular breathing, more out-of-plane motion, "
        "noise, 3 s of bubbles and 1 s of contact loss in the live recording",
        psf_world.PsfOptions(
            seed=22,
            organ_pp_px=(6.0, 22.0),
            period_jitter=0.18,
            depth_jitter=0.18,
            elevation=0.5,
            noise=0.12,
            bubbles=(34.0, 3.0),
            contact_loss=(31.0, 1.0),
        ),
    ),
}


def _frames(key: str, render: Callable[[float], np.ndarray], ts: np.ndarray) -> list[np.ndarray]:
    """The rendered frames, from $NIUTS_BENCH_CACHE when it holds them (rendering dominates a
    short run, and the frames of a set never change for given settings)."""
    cache = os.environ.get("NIUTS_BENCH_CACHE")
    path = Path(cache) / f"{key}-{len(ts)}-{ts[0]:.3f}-{ts[-1]:.3f}.npy" if cache else None
    if path is not None and path.exists():
        return list(np.load(path))
    frames = [render(float(t)) for t in ts]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, np.stack(frames))
    return frames


def own_set(name: str, fps: float, pre_s: float, live_s: float, renderer: str | None = None) -> ScoringSet:
    """A set from the project's simulator (centre plane, static probe, 0.3 mm/px); ``renderer``:
    the room's ``[sim] renderer`` (default: config.toml's)."""
    what, scenario = OWN[name]
    d = tomllib.loads((REPO / "config.toml").read_text())
    sim = d["sim"]
    if renderer is not None:
        sim["renderer"] = renderer
    sim.update({k: v for k, v in scenario.items() if k != "noise"})
    sim["noise"].update(scenario.get("noise", {}))
    sim["seed"] = 11 + list(OWN).index(name)
    room = Room(parse_config(d))
    t_pre = np.arange(int(pre_s * fps)) / fps
    t_live = pre_s + np.arange(int(live_s * fps)) / fps
    key = f"{name}-{room.cfg.sim.renderer}"
    frames = _frames(key, lambda t: room.render(t)[1][0], np.concatenate([t_pre, t_live]))
    pre, live = frames[: len(t_pre)], frames[len(t_pre) :]
    pose = room.plane_poses()[0]
    pose_inv = np.linalg.inv(pose)
    px = 0.3
    h_img, w_img = pre[0].shape

    def truth(roi: Roi) -> np.ndarray | None:
        x, y, w, h = roi
        c = pose @ np.array([(x + (w - 1) / 2) * px, (y + (h - 1) / 2) * px, 0, 1])
        out = []
        for t in np.concatenate([t_pre, t_live]):
            p = room.phantom.position(c[:3], room.breathing.displacement(t))[0]
            u, v, _, _ = pose_inv @ np.append(p, 1.0)
            out.append((u / px - (w - 1) / 2, v / px - (h - 1) / 2))
        a = np.asarray(out)
        if a.min() < 1 or (a[:, 0] + w).max() > w_img - 1 or (a[:, 1] + h).max() > h_img - 1:
            return None
        return a[len(t_pre) :]

    return ScoringSet(name, what, pre, t_pre, live, t_live, px, truth, (20, 20, w_img - 20, h_img - 10))


def psf_set(name: str, fps: float, pre_s: float, live_s: float) -> ScoringSet:
    """A set from the PSF-convolution world (0.25 mm/px)."""
    what, opts = PSF[name]
    world = psf_world.PsfWorld(opts, pre_s + live_s)
    t_pre = np.arange(int(pre_s * fps)) / fps
    t_live = pre_s + np.arange(int(live_s * fps)) / fps
    t_all = np.concatenate([t_pre, t_live])
    frames = _frames(name, world.render, t_all)
    pre, live = frames[: len(t_pre)], frames[len(t_pre) :]

    def truth(roi: Roi) -> np.ndarray | None:
        x, y, w, h = roi
        c = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
        a = world.track_point(c, 0.0, t_all) - ((w - 1) / 2, (h - 1) / 2)
        if a.min() < 1 or (a[:, 0] + w).max() > psf_world.W - 1 or (a[:, 1] + h).max() > psf_world.H - 1:
            return None
        return a[len(t_pre) :]

    return ScoringSet(name, what, pre, t_pre, live, t_live, 0.25, truth, (10, 10, psf_world.W - 10, psf_world.H - 10))
