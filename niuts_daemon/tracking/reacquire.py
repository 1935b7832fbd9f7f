"""Motion consistency for re-acquiring a lost target: what keeps a look-alike from being trusted.

A lost target is re-acquired by searching for it again, and the best match somewhere else in
the image can be an identical structure (the next wire dot of an N-wire phantom, another
vessel of the same calibre). :func:`reach` (and :func:`plausible`) is the evidence from the motion itself: the
largest displacement from the last trusted position that the measured motion allows over the
loss (the fastest speed measured while trusted, over spans long enough that a match's jitter
does not read as speed, times a factor, times the loss's length, plus the jump allowed in one
frame). A match further away is not the target, however well it correlates; the whole-frame
search (:meth:`niuts_daemon.tracking.robust.PlaneTracker.search_frame`) looks only within that
reach, and counts as rivals of its match every comparable one in the frame, within it or not.

(Following the lost target frame to frame through its doubted matches, and re-acquiring
around that chain, was tried and dropped: through a run of doubted frames the chain drifted
onto the neighbouring tissue of a sliding interface, and re-acquired it, 8 mm off.)
"""

from __future__ import annotations

import numpy as np


def measured_speed(
    hist_t: list[float], hist_xy: list[tuple[float, float]], window_s: float = 2.0, span_s: float = 0.4
) -> float:
    """The fastest speed (px/s) of the trusted history's last ``window_s``, each measured over
    at least ``span_s``: frame to frame, a match's sub-pixel jitter would read as speed."""
    if len(hist_t) < 2:
        return 0.0
    t = np.asarray(hist_t)
    xy = np.asarray(hist_xy, dtype=float)
    keep = t >= t[-1] - window_s
    t, xy = t[keep], xy[keep]
    best = 0.0
    for i in range(len(t)):
        j = int(np.searchsorted(t, t[i] + span_s))
        if j >= len(t):
            break
        best = max(best, float(np.hypot(*(xy[j] - xy[i]))) / (t[j] - t[i]))
    if best == 0.0 and len(t) >= 2 and t[-1] > t[0]:  # a history shorter than span_s
        best = float(np.hypot(*(xy[-1] - xy[0]))) / (t[-1] - t[0])
    return best


def plausible(
    xy: tuple[float, float],
    last: tuple[float, float],
    loss_s: float,
    speed_px_s: float,
    max_jump_px: float,
    factor: float,
    min_speed_px_s: float,
) -> bool:
    """Can the target have moved from ``last`` to ``xy`` in ``loss_s`` at the measured speed?"""
    reach = max_jump_px + factor * max(speed_px_s, min_speed_px_s) * max(loss_s, 0.0)
    return bool(np.hypot(xy[0] - last[0], xy[1] - last[1]) <= reach)


def reach(
    hist_t: list[float],
    hist_xy: list[tuple[float, float]],
    t: float,
    max_jump_px: float,
    factor: float,
    min_speed_px_s: float,
) -> tuple[float, float, float]:
    """The disc (x, y, r) around the last trusted position that the target can have reached by t
    at the speed measured over the trusted history (``hist_t`` must not be empty)."""
    x, y = hist_xy[-1]
    speed = max(measured_speed(hist_t, hist_xy), min_speed_px_s)
    return float(x), float(y), max_jump_px + factor * speed * max(t - hist_t[-1], 0.0)
