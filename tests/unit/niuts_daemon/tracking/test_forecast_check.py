"""The daemon's base-frame forecast check: a target far from the breathing forecast is distrusted."""

from __future__ import annotations

import numpy as np

from niuts_daemon.plane_tracking import forecast_check
from niuts_daemon.stages import TargetEstimate
from niuts_daemon.tracking.forecast import BreathingPredictor

FS = 15.0


def breathing(t: float) -> np.ndarray:
    """12 mm peak to peak along z, 2 mm along x, a 4 s period (base frame, mm)."""
    return np.array([100 + 1.0 * np.sin(2 * np.pi * t / 4), 20.0, 200 + 6.0 * np.sin(2 * np.pi * t / 4)])


def estimate(target: np.ndarray, trusted: bool = True) -> TargetEstimate:
    focus = np.array([100.0, 20.0, 200.0])
    return TargetEstimate(trusted, target - focus if trusted else None, target, focus, 0.1, 0.9)


def fed(seconds: float = 10.0) -> tuple[BreathingPredictor, float]:
    pr = BreathingPredictor(FS)
    t = 0.0
    for k in range(int(seconds * FS)):
        t = k / FS
        pr.add(t, breathing(t))
    return pr, t


def test_the_breathing_target_is_trusted_and_a_jump_of_a_structures_spacing_is_not():
    pr, t = fed()
    assert pr.ready
    nxt = t + 1 / FS
    ok = forecast_check(pr, nxt, estimate(breathing(nxt)), 2.0)
    assert ok.trusted and ok.why == ""
    # 5 mm off in one frame: what a tracker locked onto the next wire dot reports
    off = forecast_check(pr, nxt, estimate(breathing(nxt) + np.array([0.0, 0.0, 5.0])), 2.0)
    assert not off.trusted and off.error_mm is None and "breathing forecast" in off.why
    near = forecast_check(pr, nxt, estimate(breathing(nxt) + np.array([0.0, 0.0, 1.0])), 2.0)
    assert near.trusted


def test_no_judgement_without_a_ready_fresh_forecast():
    target = breathing(0.0) + 9.0
    assert forecast_check(None, 1.0, estimate(target), 2.0).trusted
    young, t = fed(2.0)  # under min_pattern_s: constant velocity only, not a forecast to judge by
    assert not young.ready and forecast_check(young, t + 1 / FS, estimate(target), 2.0).trusted
    pr, t = fed()
    stale = t + 2 * pr.max_gap_s  # a long loss: the pattern restarts from the re-acquired target
    assert forecast_check(pr, stale, estimate(target), 2.0).trusted
    untrusted = estimate(target, trusted=False)
    assert forecast_check(pr, t + 1 / FS, untrusted, 2.0) is untrusted


def test_the_forecast_path_is_the_forecast_at_each_horizon_from_one_search():
    """``predict_path`` reads the same analogs at every horizon: with a pattern of several
    breaths it is the single-horizon forecast at each, and it tracks the breathing."""
    pr, t = fed(20.0)
    hs = np.linspace(0.04, 0.15, 6)
    path = pr.predict_path(hs)
    assert path is not None and path.shape == (6, 3)
    assert np.allclose(path, [pr.predict(h) for h in hs], atol=1e-9)
    assert np.abs(path - np.array([breathing(t + h) for h in hs])).max() < 0.1  # mm, a clean breath
    short = BreathingPredictor(FS)
    short.add(0.0, breathing(0.0))
    short.add(1 / FS, breathing(1 / FS))  # before the pattern: the last velocity
    v = (breathing(1 / FS) - breathing(0.0)) * FS
    assert np.allclose(short.predict_path(hs), breathing(1 / FS) + hs[:, None] * v)
