"""Recordings read whole, for the offline tools (``niuts template build``, ``niuts track``).

The tracking package is pure computation on frames; reading a video, a frame folder or a PLUS
sequence is the drivers' job (:mod:`drivers.imaging.recording`), joined to it here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.imaging.recording import open_recording


def read_all(path: str | Path, fps: float = 30.0) -> tuple[list[np.ndarray], np.ndarray]:
    """Every frame of a recording, with its times (s); ``fps`` only for frame folders."""
    frames, ts = [], []
    for _, t, img in open_recording(path, fps=fps).frames():
        frames.append(img)
        ts.append(t)
    return frames, np.asarray(ts)
