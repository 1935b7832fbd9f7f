"""Re-acquisition after a loss must not trust a look-alike: the plausible reach, and rivals
anywhere in the frame (niuts_daemon/tracking/reacquire.py and its use in robust.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from niuts_daemon.tracking import reacquire
from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams


def speckle(rng: np.random.Generator, h: int, w: int, blur: float = 1.5) -> np.ndarray:
    img = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), blur)
    return ((img - img.min()) / np.ptp(img) * 200 + 20).astype(np.uint8)


class Scene:
    """A speckle background with the target (a 32 px patch) and an identical look-alike."""

    def __init__(self, seed: int = 3):
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.bg = speckle(rng, 240, 320, 1.0) // 3 + 40  # low contrast: nothing resembles the patch
        self.patch = speckle(rng, 32, 32)

    def frame(self, target: tuple[int, int] | None, look_alike: tuple[int, int] | None) -> np.ndarray:
        img = self.bg.copy()
        for p in (target, look_alike):
            if p is not None:
                img[p[1] : p[1] + 32, p[0] : p[0] + 32] = self.patch
        noise = self.rng.integers(-4, 5, img.shape)
        return np.clip(img.astype(int) + noise, 0, 255).astype(np.uint8)


def test_a_look_alike_is_not_trusted_after_a_loss_and_the_target_is_when_it_returns():
    """The fCal case: the target is lost (here: it vanishes), an identical structure 90 px away
    is the best match in the frame, and the measured motion cannot carry the target there."""
    sc = Scene()
    tr = PlaneTracker(sc.patch, None, TrackerParams(predict=False))
    tr.start_at(100, 100, 0.0)
    t, dt = 0.0, 1 / 15
    for k in range(10):  # slow, trusted motion: 1 px a frame
        t += dt
        out = tr.step(sc.frame((100 + k, 100), (200, 100)), t)
        assert out.state == "tracking", k
    for _ in range(30):  # 2 s without the target; the look-alike stays
        t += dt
        out = tr.step(sc.frame(None, (200, 100)), t)
        assert out.pos is None and out.state == "lost", "a look-alike was trusted or became a candidate"
    for _ in range(4):  # the target is back, its twin still there: a whole-frame search cannot tell them apart
        t += dt
        out = tr.step(sc.frame((112, 100), (200, 100)), t)
        assert out.pos is None and out.why == "rival peak"
    for _ in range(4):  # the twin gone, the target is re-acquired where it is
        t += dt
        out = tr.step(sc.frame((112, 100), None), t)
    assert out.state == "tracking" and out.pos == pytest.approx((112, 100), abs=0.5)


def test_a_whole_frame_match_on_the_path_is_doubted_when_its_twin_lies_off_the_path():
    """After a loss, restricting the search to the breathing path (or the reach) does not remove
    the ambiguity: a twin of the match anywhere in the frame is a rival."""
    sc = Scene(7)
    path = np.array([[196.0, 96.0], [204.0, 104.0]])  # the path covers the look-alike only
    tr = PlaneTracker(sc.patch, None, TrackerParams(predict=False), pattern_xy=path, pattern_fs=None)
    img = sc.frame((40, 40), (200, 100))
    x, y, s = tr.search_frame(img, reach=(60.0, 60.0, 250.0))  # the target was last seen near (60, 60)
    assert (x, y) == pytest.approx((200, 100), abs=0.5) and s > 0.9  # the best match on the path ...
    assert tr._doubt(s) == "rival peak"  # ... has a twin off it, within reach
    x, y, s = tr.search_frame(img, reach=(200.0, 100.0, 60.0))  # the twin is beyond the reach ...
    assert (x, y) == pytest.approx((200, 100), abs=0.5)
    assert tr._doubt(s) == "rival peak"  # ... but may be the target, faster than measured
    tr.search_frame(img)  # a lost start, with no motion to bound the search: on the path alone
    assert tr._doubt(s) == ""


def test_measured_speed_ignores_frame_to_frame_jitter():
    rng = np.random.default_rng(1)
    t = list(np.arange(30) / 15)
    xy = [(5.0 * ti + rng.normal(0, 0.5), 3.0 + rng.normal(0, 0.5)) for ti in t]
    frame_to_frame = max(np.hypot(*np.subtract(b, a)) * 15 for a, b in zip(xy, xy[1:], strict=False))
    assert frame_to_frame > 15.0  # the jitter, read as speed
    assert 4.0 <= reacquire.measured_speed(t, xy) < 10.0  # the true 5 px/s, plus a little of it
    assert reacquire.measured_speed([0.0], [(1.0, 1.0)]) == 0.0


def test_plausible_reach_grows_with_the_loss_and_the_speed():
    # reach = max_jump (6) + factor (1.5) x speed x loss
    assert reacquire.plausible((12, 0), (0, 0), 1.0, 5.0, 6.0, 1.5, 1.0)  # 12 <= 13.5
    assert not reacquire.plausible((16, 0), (0, 0), 1.0, 5.0, 6.0, 1.5, 1.0)  # 16 > 13.5
    assert reacquire.plausible((16, 0), (0, 0), 2.0, 5.0, 6.0, 1.5, 1.0)  # 16 <= 21
    assert reacquire.plausible((16, 0), (0, 0), 1.0, 0.0, 6.0, 1.5, 10.0)  # the floor on the speed: 21
    assert not reacquire.plausible((16, 0), (0, 0), 1.0, 0.0, 6.0, 1.5, 1.0)


def test_a_loss_soon_after_a_re_acquisition_is_still_searched_around_the_breathing_forecast():
    """Five frames tracked since a re-acquisition are under the forecast's 0.5 s of history. A
    loss then used to get no forecast: the whole frame was searched, and a static look-alike
    beside a target dwelling at end-inhale stayed consistent for the re-acquisition's 3 frames
    (trusted 3 mm off in bench/tracking.py, 25 mm breathing). The short history is matched on
    the samples it spans, and the forecast follows the pattern, not a straight line."""
    fs = 15.0
    tt = np.arange(0, 20, 1 / fs)
    pattern = np.column_stack([100 + 30 * np.sin(np.pi * tt / 4.0) ** 4, 80 + 0 * tt])  # 4 s breaths
    img = np.zeros((32, 32), np.uint8)
    tr = PlaneTracker(img, None, TrackerParams(), pattern, fs)
    t0 = 9.0  # inhaling: 1 s before end-inhale (10 s)
    for k in range(5):  # what a re-acquisition leaves: 3 candidates and 2 tracked frames
        t = t0 + k / fs
        tr.hist_t.append(t)
        tr.hist_xy.append((100 + 30 * np.sin(np.pi * t / 4.0) ** 4, 80.0))
    assert len(tr.hist_t) < tr.predictor.k  # shorter than history_s
    t_lost = tr.hist_t[-1] + 0.8
    f = tr._forecast(t_lost)
    assert f is not None
    truth = 100 + 30 * np.sin(np.pi * t_lost / 4.0) ** 4
    v = (tr.hist_xy[-1][0] - tr.hist_xy[-2][0]) * fs
    linear = tr.hist_xy[-1][0] + v * 0.8
    assert abs(f[0] - truth) < 2.0 and abs(linear - truth) > 5.0, (f, truth, linear)
    old_t, old_xy = list(tr.hist_t), list(tr.hist_xy)
    tr.hist_t[:] = [t - 1.0 for t in old_t[:3]] + old_t[-3:]  # 3 samples, a 1 s loss, 3 samples
    tr.hist_xy[:] = old_xy[:3] + old_xy[-3:]
    assert tr._forecast(t_lost) is None  # not matched across the loss; 3 samples are too few
    tr.hist_t[:] = old_t[:2]  # two samples: nothing to match, no forecast
    tr.hist_xy[:] = old_xy[:2]
    assert tr._forecast(t_lost) is None
