#!/usr/bin/env python3
"""Render the simulator gallery: both planes with each noise factor, and the ground-truth motion.

pip install -e '.[plot]' && python docs/make_gallery.py    # writes docs/gallery/*.png
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np

from niuts_daemon.config import NoiseConfig, parse_config
from simroom.room import Room

HERE = Path(__file__).resolve().parent
OUT = HERE / "gallery"
CONFIG = HERE.parent / "config.toml"

CASES = [
    ("baseline", "speckle only (NF1 weak)", {}),
    ("nf1", "NF1 strong thermal noise", {"nf1": 0.8}),
    ("nf2", "NF2 stone and rib shadows", {"nf2": 1.0}),
    ("nf3", "NF3 texture change (t = 1.4 s)", {"nf3": 1.0}),
    ("nf4", "NF4 bubbles at the focus", {"nf4": 1.0}),
    ("nf5", "NF5 oscillation blur", {"nf5": 1.0}),
    ("nf6", "NF6 contact half lost", {"nf6": 0.5}),
]


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)
    return out


def main() -> None:
    OUT.mkdir(exist_ok=True)
    d = tomllib.loads(CONFIG.read_text())
    plain = Room(parse_config(d))
    d["sim"].update(stone=True, rib=True)
    shadows = Room(parse_config(d))
    for name, title, lv in CASES:
        room = shadows if name == "nf2" else plain
        t = 1.4 if name == "nf3" else 0.0
        levels = NoiseConfig(**{"nf2": 0.0, **lv}) if name != "nf2" else NoiseConfig(**lv)
        disp = room.breathing.displacement(0.0)
        tiles = []
        for i, (sc, pose) in enumerate(zip(room.scanners, room.plane_poses(), strict=True)):
            img = sc.render(pose, disp, t, levels, room.target0)
            tile = label(img, f"{room.cfg.imaging.planes[i].name}: {title}")
            cv2.drawMarker(tile, (200, 200), (0, 0, 255), cv2.MARKER_CROSS, 12, 1)
            tiles.append(tile)
        cv2.imwrite(str(OUT / f"{name}.png"), np.hstack([tiles[0], np.full((300, 4, 3), 255, np.uint8), tiles[1]]))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(0, 40, 1 / 30)
    disp = np.array([plain.breathing.displacement(x) for x in t])
    fig, ax = plt.subplots(figsize=(9, 3.2))
    for k, lab in enumerate("xyz"):
        ax.plot(t, disp[:, k], label=f"{lab} (base)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("target displacement (mm)")
    ax.set_title("Ground-truth respiratory motion of the target (Lujan cos^2n, per-breath variation, drift)")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(OUT / "motion.png", dpi=100)
    print(f"wrote {len(CASES) + 1} images to {OUT}")


if __name__ == "__main__":
    main()
