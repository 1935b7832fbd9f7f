"""Online NIUTS tracking in one plane: prediction, a sized search window, loss and re-acquisition.

* **Prediction** from the quasi-periodic motion. The maximum-likelihood trajectory of the
  pre-operative recording is the breathing pattern; the last ``history_s`` of the live
  trajectory (as displacements from its newest point) is matched against every window of
  that pattern, and the pattern's own displacement over the horizon after the best matches
  (the ``analogs`` best, from different breaths, weighted by 1/cost) is the prediction
  (analog forecasting: no model fitting, robust to the cos^2n shape and to a baseline shift).
  Without a pattern it falls back to constant velocity.
* **Search window** centred on the prediction, its half-size grown with the predicted
  step: ``r = r_min + k * |step|`` (bounded), so slow phases cost little.
* **Loss** (independent evidence must agree before a position is trusted; distrust is cheap,
  power only pauses, a trusted error is not): a peak correlation under the threshold, a match
  on the frame's edge (the target leaving the image), a rival peak (another local maximum
  nearly as high), a ridge (a score that hardly falls along one axis), phase-bank entries that
  disagree (fewer than ``min_bank_agreement`` put the target within ``agree_px``), a match
  further from the prediction than the motion model allows, or off the breathing path (the
  pre-operative curve plus a margin for drift). A lost target has no position; the output
  says why.
* **Phase bank**: with a template bank (:func:`niuts_daemon.tracking.template.phase_bank`) every entry
  is matched and the best one wins, so the template fits the current breathing phase. Each
  entry's match is taken less its own offset from the target's reference point, measured at
  the operator's frame (``offsets``, :func:`~niuts_daemon.tracking.template.entry_offsets`):
  whichever entry wins, the same tissue is at the same place.
* **Sub-pixel**: a match the tracker may trust is refined from its correlation peak to the
  continuous maximum (ECC, :func:`~niuts_daemon.tracking.ncc.refine`; ``refine_subpixel``)
  instead of the parabola through three scores per axis.
* **Re-acquisition**: for a short loss (up to ``forecast_s``) the breathing pattern is
  forecast across the gap from the last trusted history and a wide window (``r_max_px``) around
  that forecast is searched, and a match is a candidate only within ``max_jump_px`` plus
  ``forecast_slack_px_s`` per second of loss of the forecast, so a look-alike elsewhere on the
  path cannot capture the tracker;
  after a longer loss, or without a pattern, a coarse-to-fine search of the whole frame, taking
  a match only within the reach the measured motion allows since the last trusted position
  (:mod:`niuts_daemon.tracking.reacquire`) and counting as its rivals every comparable match
  in the frame, within reach or not. Either way a match is trusted only after
  ``reacquire_frames`` consecutive consistent matches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from niuts_daemon.tracking import reacquire
from niuts_daemon.tracking.ncc import PreparedTemplate, peak, refine, search_box


@dataclass(frozen=True)
class TrackerParams:
    """Online tracking parameters (px, s)."""

    min_correlation: float = 0.4  # tracking loss; the interlock's power gate is separate and stricter
    r_min_px: int = 8
    r_max_px: int = 40
    k_step: float = 2.0
    max_jump_px: float = 6.0
    reacquire_frames: int = 3
    history_s: float = 0.5
    predict: bool = True
    path_margin_px: float = 12.0  # matches must lie within the pre-operative trajectory's box + this
    min_peak_margin: float = 0.08  # the best peak must beat the best one elsewhere by this much
    min_peak_drop: float = 0.05  # ... and drop by this much a quarter template (>= 4 px) away along x and y
    forecast_s: float = 2.0  # re-acquire around the pattern forecast for losses up to this long
    forecast_slack_px_s: float = 4.0  # ... accepting a match within max_jump_px + this x the loss's length
    min_bank_agreement: int = 2  # with a bank, this many entries must put the target at one place ...
    agree_px: float = 2.0  # ... within this distance of each other, the best at min_correlation or better ...
    support_min_correlation: float = 0.2  # ... and each supporting entry's own peak at least this high
    plausible_speed_factor: float = 1.5  # after a long loss, a match is plausible within max_jump_px + this x
    min_plausible_speed_px_s: float = 10.0  # ... the fastest measured speed (at least this) x the loss's length
    refine_subpixel: bool = True  # ECC from the peak (ncc.refine) instead of the parabola alone


@dataclass
class TrackOutput:
    """One frame's result: top-left position (px) or None when not trusted."""

    state: str  # tracking | lost | reacquiring
    pos: tuple[float, float] | None
    score: float
    predicted: tuple[float, float] | None = None
    why: str = ""  # why the position is not trusted (empty when it is)


class Predictor:
    """Analog forecast of the next position from the breathing pattern (or constant velocity)."""

    def __init__(self, pattern_xy: np.ndarray | None, pattern_fs: float | None, history_s: float, analogs: int = 3):
        self.analogs = analogs
        self.pattern = None if pattern_xy is None else np.asarray(pattern_xy, dtype=float)
        self.fs = pattern_fs
        self.k = max(3, int(round(history_s * pattern_fs))) if pattern_fs else 3

    def predict(self, hist_t: np.ndarray, hist_xy: np.ndarray, horizon_s: float) -> np.ndarray:
        """Position ``horizon_s`` after the newest of the (t, xy) history."""
        return self.predict_path(hist_t, hist_xy, np.array([horizon_s], dtype=float))[0]

    def predict_path(
        self,
        hist_t: np.ndarray,
        hist_xy: np.ndarray,
        horizons_s: np.ndarray,
        k: int | None = None,
        costs: dict | None = None,
    ) -> np.ndarray:
        """Positions at each of ``horizons_s`` (N,) after the newest of the (t, xy) history,
        (N, dim): one search for the analogs (among the pattern's windows that reach the
        longest horizon), read at every horizon. One horizon gives :meth:`predict`. ``k``: match
        this many samples of history instead of ``history_s``'s (a shorter history).

        ``costs``: a dict the caller keeps for as long as the pattern and the history stay the
        same. The match cost of every window of the pattern does not depend on the horizons
        (the horizons only bound which windows may be used), so it is computed once into it and
        reused by the next call, with the same result as computing it again."""
        k = self.k if k is None else max(3, k)
        hs = np.maximum(np.asarray(horizons_s, dtype=float), 0.0)
        last = hist_xy[-1]
        if len(hist_t) < 2:
            return np.repeat(last[None, :], len(hs), axis=0)
        v = (hist_xy[-1] - hist_xy[-2]) / max(hist_t[-1] - hist_t[-2], 1e-6)
        linear = last[None, :] + hs[:, None] * v[None, :]
        if self.pattern is None or len(hist_t) < 3 or len(self.pattern) < k + 2:
            return linear
        if self.fs is None:
            raise ValueError("a breathing pattern needs its sample rate (pattern_fs)")
        # resample the recent history at the pattern's rate, as displacements from the newest point
        ts = hist_t[-1] - np.arange(k)[::-1] / self.fs
        if ts[0] < hist_t[0] - 1e-6:  # (np.interp holds the end value across that rounding)
            return linear
        pat = self.pattern
        hf = hs * self.fs
        h0 = hf.astype(int)
        frac = hf - h0
        n = len(pat) - k - int(h0.max()) - 1
        if n <= 0:
            return np.repeat(last[None, :], len(hs), axis=0)
        all_costs = None if costs is None else costs.get(k)
        if all_costs is None:
            rec = np.column_stack([np.interp(ts, hist_t, hist_xy[:, j]) for j in range(hist_xy.shape[1])]) - last
            # every window of the pattern (those that reach horizon 0), as displacements from
            # its newest point (vectorised); a horizon h uses the first len - k - h - 1 of them
            n_all = len(pat) - k - 1
            all_costs = np.zeros(n_all)
            for j in range(pat.shape[1]):  # per axis, on views of the pattern (no copy of its windows)
                wins = np.lib.stride_tricks.sliding_window_view(pat[: n_all + k - 1, j], k)  # (n_all, k)
                dev = wins - (pat[k - 1 : n_all + k - 1, j][:, None] + rec[None, :, j])
                all_costs += np.einsum("ij,ij->i", dev, dev)
            if costs is not None:
                costs[k] = all_costs
        cost = all_costs[:n]
        # the few best analogs from different breaths (at least a window apart), averaged with
        # weights 1/cost: one best window alone jumps between breaths from cycle to cycle
        picks: list[int] = []
        for i in np.argsort(cost):
            if all(abs(int(i) - q) >= k for q in picks):
                picks.append(int(i))
                if len(picks) == self.analogs:
                    break
        js = np.asarray(picks) + k - 1  # the analogs' newest samples
        w = 1.0 / (cost[picks] + 1e-6 * k)
        # ahead[h, a]: analog a's position at horizon h
        ahead = pat[js[None, :] + h0[:, None]] + frac[:, None, None] * (
            pat[js[None, :] + h0[:, None] + 1] - pat[js[None, :] + h0[:, None]]
        )
        step = ((ahead - pat[js][None, :, :]) * w[None, :, None]).sum(axis=1) / w.sum()
        return last[None, :] + step


@dataclass
class PlaneTracker:
    """Tracks one (robust) template in one plane's frames."""

    image: np.ndarray
    mask: np.ndarray | None
    params: TrackerParams = TrackerParams()
    pattern_xy: np.ndarray | None = None
    pattern_fs: float | None = None
    entries: list | None = None  # [(image, mask)]: a phase bank; the best-matching entry wins
    offsets: list | None = None  # [(dx, dy)] px per entry: its match minus the target's reference point
    _prep: dict = field(default_factory=dict)
    _coarse: dict = field(default_factory=dict)

    def __post_init__(self):
        self.h, self.w = self.image.shape
        if not self.entries:
            self.entries = [(self.image, self.mask)]
        if self.offsets is None:
            self.offsets = [(0.0, 0.0)] * len(self.entries)
        if len(self.offsets) != len(self.entries) or not np.all(np.isfinite(np.asarray(self.offsets, float))):
            raise ValueError(
                f"PlaneTracker: {len(self.offsets)} offsets for {len(self.entries)} entries, or not finite"
            )
        self.entry = 0  # the entry that matched last
        self.last_margin = 1.0
        self.last_drop = 1.0
        self.last_support = 1
        self.at_border = False
        self.box = None
        if self.pattern_xy is not None and len(self.pattern_xy):
            m = self.params.path_margin_px
            self.box = (self.pattern_xy.min(axis=0) - m, self.pattern_xy.max(axis=0) + m)
        self.predictor = Predictor(
            self.pattern_xy if self.params.predict else None, self.pattern_fs, self.params.history_s
        )
        self.hist_t: list[float] = []
        self.hist_xy: list[tuple[float, float]] = []
        self.state = "lost"
        self.consistent = 0
        self.last: tuple[float, float] | None = None
        self._candidates: list[tuple[float, tuple[float, float]]] = []

    @property
    def bank(self) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """The phase bank; never None once __post_init__ has run."""
        if self.entries is None:
            raise RuntimeError("PlaneTracker.entries read before __post_init__ set it")
        return self.entries

    def _prepared(self, k: int, shape) -> PreparedTemplate:
        p = self._prep.get((k, shape))
        if p is None:
            img, m = self.bank[k]
            p = self._prep[(k, shape)] = PreparedTemplate(img, m, shape)
        return p

    def _best(self, region: np.ndarray, prepared) -> tuple[float, float, float, np.ndarray, int]:
        """The best entry's peak (x, y, score, score map, entry); counts in ``last_support``
        the entries that agree with it: independent evidence that it is the target, since a
        look-alike rarely resembles the target at more than one breathing phase."""
        peaks = []
        best = None
        spectra = None  # the region's DFTs, shared by every entry (one template size, one region)
        for k in range(len(self.bank)):
            pt = prepared(k, region.shape)
            if spectra is None:
                spectra = pt.spectra(region)
            sc = pt.scores(region, spectra)
            px, py, s = peak(sc)
            peaks.append((px, py, s))
            if best is None or s > best[2]:
                best = (px, py, s, sc, k)
        if best is None:
            raise RuntimeError("PlaneTracker has an empty phase bank")
        offs = self.offsets or [(0.0, 0.0)] * len(peaks)
        bx, by = best[0] - offs[best[4]][0], best[1] - offs[best[4]][1]  # compared at the reference point
        p = self.params
        # an entry supports the best one when its own peak lies at the same place: an entry cut at
        # another breathing phase correlates less with the tissue now (deformed, out of plane),
        # but a look-alike of one entry does not put the others' peaks on it
        self.last_support = sum(
            1
            for (px, py, s), (ox, oy) in zip(peaks, offs, strict=True)
            if s >= p.support_min_correlation and (px - ox - bx) ** 2 + (py - oy - by) ** 2 <= p.agree_px**2
        )
        return best

    def _doubt(self, s: float) -> str:
        """Why the last match is not to be trusted on its own evidence ('' when it is)."""
        p = self.params
        if s < p.min_correlation:
            return "correlation"
        if self.at_border:
            return "frame edge"
        if self.last_margin < p.min_peak_margin:
            return "rival peak"
        if self.last_drop < p.min_peak_drop:
            return "ridge"
        if len(self.bank) >= 2 and self.last_support < min(p.min_bank_agreement, len(self.bank)):
            return "bank disagrees"
        return ""

    def match_window(self, img: np.ndarray, cx: float, cy: float, r: int, rivals_px: float | None = None):
        """Best match with its top-left within +-r px of (cx, cy); (x, y, score).

        The peak margin (ambiguity) is taken against rival peaks within ``rivals_px`` of
        (cx, cy) (all of the window when None): a rival further out than the motion model
        allows could not be accepted anyway, so it is not a reason to doubt the best one."""
        H, W = img.shape
        box = search_box(cx, cy, r, img.shape, (self.h, self.w))
        if box is None:  # no position within the window keeps the template inside the frame
            self.at_border, self.last_margin, self.last_drop = True, 0.0, 0.0
            return float(np.clip(cx, 0, W - self.w)), float(np.clip(cy, 0, H - self.h)), -1.0
        x0, y0, x1, y1 = box
        region = img[y0 : y1 + self.h, x0 : x1 + self.w]
        px, py, s, sc, k = self._best(region, self._prepared)
        self.entry = k
        if rivals_px is not None:
            yy, xx = np.mgrid[y0 : y0 + sc.shape[0], x0 : x0 + sc.shape[1]]
            sc = np.where((xx - cx) ** 2 + (yy - cy) ** 2 <= rivals_px**2, sc, -1.0)
        self.last_margin = _peak_margin(sc, px, py, s, max(3, min(self.w, self.h) // 4))
        self.last_drop = _peak_drop(sc, px, py, s, max(4, min(self.w, self.h) // 4))
        x, y = x0 + px, y0 + py
        # a peak on the frame's edge is where a window clipped by the edge ends: the target may
        # be leaving the image, and the best match is then a look-alike, not a position
        self.at_border = not (0.5 <= x <= W - self.w - 0.5 and 0.5 <= y <= H - self.h - 0.5)
        if self.params.refine_subpixel and s >= self.params.min_correlation and not self.at_border:
            fine = refine(img, *self.bank[k], x, y)  # the winning entry, its own mask
            if fine is not None:
                x, y = fine
        if s >= self.params.min_correlation:  # the entry's own reference offset (a lost match keeps its raw peak)
            ox, oy = self.offsets[k]  # type: ignore[index]
            x, y = x - ox, y - oy
        return x, y, s

    def _prepared_coarse(self, k: int, shape) -> PreparedTemplate:
        p = self._coarse.get((k, shape))
        if p is None:
            img, m = self.bank[k]
            small_m = None if m is None else (cv2.pyrDown(m.astype(np.float32)) > 0.5).astype(np.uint8)
            p = self._coarse[(k, shape)] = PreparedTemplate(cv2.pyrDown(img), small_m, shape)
        return p

    def search_frame(self, img: np.ndarray, reach: tuple[float, float, float] | None = None):
        """Coarse-to-fine whole-frame search: half resolution, then +-3 px at full resolution.

        ``reach`` (x, y, r: top-left px) is where the measured motion can have carried the
        target since it was last seen: a match further away is not taken, but it still counts
        as a rival of the one that is."""
        small = cv2.pyrDown(img)
        near = None
        if reach is not None:
            yy, xx = np.mgrid[0 : small.shape[0] - self.h // 2 + 1, 0 : small.shape[1] - self.w // 2 + 1]
            near = (2 * xx - reach[0]) ** 2 + (2 * yy - reach[1]) ** 2 <= reach[2] ** 2
        best = None
        spectra = None
        for k in range(len(self.bank)):
            pt = self._prepared_coarse(k, small.shape)
            if spectra is None:
                spectra = pt.spectra(small)
            sc = raw = pt.scores(small, spectra)
            if near is not None and near.shape == raw.shape:
                sc = np.where(near, raw, -1.0).astype(np.float32)
            if self.box is not None:  # only where the target can be: on its pre-operative path
                lo, hi = self.box
                keep = np.zeros_like(sc, dtype=bool)
                keep[
                    max(0, int(lo[1] / 2)) : max(0, int(hi[1] / 2) + 1),
                    max(0, int(lo[0] / 2)) : max(0, int(hi[0] / 2) + 1),
                ] = True
                sc = np.where(keep, sc, -1.0).astype(np.float32)
            cx, cy, cs = peak(sc)
            if best is None or cs > best[2]:
                best = (cx, cy, cs, raw if near is not None else sc)
        if best is None:
            raise RuntimeError("PlaneTracker has an empty phase bank")
        cx, cy, cs, raw = best
        # after a loss the match is sought within reach, but its rivals anywhere in the frame: a
        # look-alike of the target within reach (or on the path) and the target itself beyond
        # it (faster than measured, or carried off the path by the probe) are two candidates,
        # and this search alone cannot tell which is which (a lost start looks on the path)
        margin = _peak_margin(raw, cx, cy, cs, max(2, min(self.w, self.h) // 8))
        x, y, s = self.match_window(img, 2 * cx, 2 * cy, 3)
        self.last_margin = margin
        return x, y, s

    def step(self, img: np.ndarray, t: float) -> TrackOutput:
        """Track in the next frame captured at t (s)."""
        p = self.params
        if self.state == "tracking" and self.last is not None:
            pred = (
                self.predictor.predict(np.asarray(self.hist_t), np.asarray(self.hist_xy), t - self.hist_t[-1])
                if self.hist_t
                else np.asarray(self.last)
            )
            step_len = float(np.hypot(*(pred - np.asarray(self.last))))
            r = int(np.clip(p.r_min_px + p.k_step * step_len, p.r_min_px, p.r_max_px))
            x, y, s = self.match_window(img, pred[0], pred[1], r, rivals_px=2 * p.max_jump_px)
            H, W = img.shape
            if not (0.5 <= pred[0] <= W - self.w - 0.5 and 0.5 <= pred[1] <= H - self.h - 0.5):
                self.at_border = True  # the motion carries the target out of the image
            why = self._doubt(s)
            if not why and np.hypot(x - pred[0], y - pred[1]) > p.max_jump_px:
                why = "jump off the prediction"
            if not why and not self._on_path(x, y):
                why = "off the breathing path"
            if why:
                self.state, self.consistent = "lost", 0
                return TrackOutput("lost", None, s, (float(pred[0]), float(pred[1])), why)
            self._accept(x, y, t)
            return TrackOutput("tracking", (x, y), s, (float(pred[0]), float(pred[1])))
        pred = self._forecast(t)
        if pred is not None:
            x, y, s = self.match_window(img, pred[0], pred[1], p.r_max_px, rivals_px=p.r_max_px / 2)
        else:
            x, y, s = self.search_frame(img, self._reach(t))
        why = self._doubt(s) or ("" if self._on_path(x, y) else "off the breathing path")
        if why:
            self.state, self.consistent = "lost", 0
            return TrackOutput("lost", None, s, why=why)
        if pred is not None and np.hypot(x - pred[0], y - pred[1]) > p.max_jump_px + p.forecast_slack_px_s * (
            t - self.hist_t[-1]
        ):
            self.state, self.consistent = "lost", 0  # too far from where the breathing puts it
            return TrackOutput("lost", None, s, (float(pred[0]), float(pred[1])), "off the forecast")
        disc = self._reach(t)
        if disc is not None and np.hypot(x - disc[0], y - disc[1]) > disc[2]:
            self.state, self.consistent = "lost", 0  # further than the measured motion can carry it
            return TrackOutput("lost", None, s, why="implausible jump")
        near = self.last is not None and np.hypot(x - self.last[0], y - self.last[1]) <= max(
            p.max_jump_px, p.r_max_px / 2
        )
        self.consistent = self.consistent + 1 if (self.state == "reacquiring" and near) else 1
        self.last = (x, y)
        self._candidates.append((t, (x, y)))
        del self._candidates[: -p.reacquire_frames]
        if self.consistent >= p.reacquire_frames:
            self.state = "tracking"
            # the consistent candidates join the history; after a long loss the old history
            # is stale and they replace it
            if pred is None:
                self.hist_t.clear()
                self.hist_xy.clear()
            for tc, xy in self._candidates[:-1]:
                self.hist_t.append(tc)
                self.hist_xy.append(xy)
            self._accept(x, y, t)
            return TrackOutput("tracking", (x, y), s)
        self.state = "reacquiring"
        pr = None if pred is None else (float(pred[0]), float(pred[1]))
        return TrackOutput("reacquiring", None, s, pr, "re-acquiring")

    def _reach(self, t: float) -> tuple[float, float, float] | None:
        """The disc (x, y, r) the measured motion can have carried the target to by t from its last
        trusted position (None without a trusted history: a lost start searches everywhere)."""
        if not self.hist_t:
            return None
        p = self.params
        return reacquire.reach(
            self.hist_t, self.hist_xy, t, p.max_jump_px, p.plausible_speed_factor, p.min_plausible_speed_px_s
        )

    def _forecast(self, t: float) -> np.ndarray | None:
        """Where the breathing pattern puts the target at t, forecast from the last trusted
        history across a loss of up to ``forecast_s``; None without a pattern or history."""
        p = self.params
        if not p.predict or self.predictor.pattern is None or not self.hist_t or t - self.hist_t[-1] > p.forecast_s:
            return None
        # a history shorter than history_s (tracked a few frames since a re-acquisition) is
        # matched on what it spans: without a forecast the next loss searches the whole frame,
        # where a static look-alike beside a target dwelling at end-inhale stayed consistent
        # for the 3 frames of a re-acquisition (trusted 3 mm off, 25 mm breathing)
        fs = self.predictor.fs or 0.0
        if fs <= 0:
            return None
        # only the samples since the history's last gap (a loss): a window interpolated across
        # it would match a straight line drawn over the loss; and at least half of history_s
        # (a few samples only tell the velocity: at a pause, end-inhale and end-exhale alike)
        h = np.asarray(self.hist_t)
        gaps = np.flatnonzero(np.diff(h) > 2.5 / fs)
        first = int(gaps[-1]) + 1 if len(gaps) else 0
        k = min(self.predictor.k, int(math.floor((h[-1] - h[first]) * fs + 1e-6)) + 1)
        if len(h) - first < 3 or k < max(3, (self.predictor.k + 1) // 2):
            return None
        return self.predictor.predict_path(
            np.asarray(self.hist_t), np.asarray(self.hist_xy), np.array([t - self.hist_t[-1]]), k
        )[0]

    def _on_path(self, x: float, y: float) -> bool:
        """Is (x, y) near the breathing path (the pre-operative ML trajectory, a curve, not
        its bounding box), within ``path_margin_px`` for baseline drift?"""
        if self.box is None or self.pattern_xy is None:  # the box is only set from pattern_xy
            return True
        d2 = ((self.pattern_xy - (x, y)) ** 2).sum(axis=1).min()
        return bool(d2 <= self.params.path_margin_px**2)

    def start_at(self, x: float, y: float, t: float) -> None:
        """Begin tracking at a known position (the template's own origin)."""
        self.state = "tracking"
        self.hist_t.clear()
        self.hist_xy.clear()
        self._candidates.clear()
        self._accept(x, y, t)

    def _accept(self, x: float, y: float, t: float) -> None:
        self.last = (x, y)
        self.hist_t.append(t)
        self.hist_xy.append((x, y))
        keep = max(64, self.predictor.k * 4)
        if len(self.hist_t) > keep:
            del self.hist_t[: len(self.hist_t) - keep]
            del self.hist_xy[: len(self.hist_xy) - keep]


def _peak_margin(scores: np.ndarray, px: float, py: float, best: float, exclude: int) -> float:
    """Best score minus the best rival peak (a local maximum) outside a (2*exclude+1)^2 box around
    the peak. Rivals are other peaks, not the best one's own shoulder: an echo elongated by the
    lateral point-spread function has a broad peak, and its flank is no second candidate."""
    bx, by = int(round(px)), int(round(py))
    sc = np.where(scores >= cv2.dilate(scores, np.ones((3, 3), np.uint8)), scores, -1.0)
    sc[max(0, by - exclude) : by + exclude + 1, max(0, bx - exclude) : bx + exclude + 1] = -1.0
    return float(best - sc.max()) if sc.size else 1.0


def _peak_drop(scores: np.ndarray, px: float, py: float, best: float, d: int) -> float:
    """How far the score falls d px from the peak, along the flatter of x and y (a ridge, as on a
    laterally uniform texture, localises the target along one axis only)."""
    bx, by = int(round(px)), int(round(py))
    H, W = scores.shape
    xs = [scores[by, x] for x in (bx - d, bx + d) if 0 <= x < W]
    ys = [scores[y, bx] for y in (by - d, by + d) if 0 <= y < H]
    if not xs or not ys:
        return 1.0
    return float(min(best - max(xs), best - max(ys)))
