"""What the cycle tracks each plane with, and the tracks so far.

Two ways, per ``tracking.method``:

* ``plain``: the first tracked frame's ROI is each plane's template (eq. 1-3), cut by the
  cycle when tracking starts (:meth:`PlaneTracking.cut`);
* ``robust``: the NIUTS robust templates, loaded from their files at start-up or built by the
  operator from the pre-operative clip (:meth:`PlaneTracking.use_templates`), one
  :class:`~niuts_daemon.tracking.robust.PlaneTracker` per plane.

Pure: frames in, tracks out; the cycle does the waiting and the timing.

:func:`forecast_check` is the base-frame evidence the image alone lacks: a target the planes
agree on, but far from where the servo's breathing predictor forecast it, is distrusted (a
look-alike the trackers locked onto moves the target by a structure's spacing in one frame,
breathing does not).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from drivers.base import Frame
from niuts_daemon.config import Config, PlaneConfig
from niuts_daemon.stages import TargetEstimate
from niuts_daemon.tracking import plain
from niuts_daemon.tracking.forecast import BreathingPredictor


def roi(plane: PlaneConfig) -> tuple[int, int, int, int]:
    """A plane's template ROI: x, y, w, h in px of its first frame."""
    x, y, w, h = plane.roi_px
    return (x, y, w, h)


class PlaneTracking:
    """Every plane's template and tracker state (``templates``, ``tracks``, ``robust``)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        t = cfg.tracking
        self.params = plain.TrackParams(
            t.search_radius_px, cfg.target.min_correlation, t.max_jump_px, t.reacquire_frames
        )
        self.rois = [roi(p) for p in cfg.imaging.planes]
        self.planes = len(cfg.imaging.planes)
        self.templates: tuple[plain.Template, ...] | None = None  # what locate reads (the robust ones flattened)
        self.tracks: tuple[plain.PlaneTrack, ...] = ()
        self.robust: list[Any] | None = None  # one PlaneTracker per plane when tracking.method = robust
        self._robust_templates: tuple[plain.Template, ...] = ()
        if t.method == "robust":
            self._load_robust()

    def _load_robust(self) -> None:
        """Load each plane's robust template file (clear errors name the file)."""
        from niuts_daemon.tracking import template as tm

        tpls = []
        for p in self.cfg.imaging.planes:
            if p.template_file is None:  # the configuration refuses this; said here too
                raise tm.TemplateError(f"plane {p.name}: tracking.method = robust needs its template_file")
            t = tm.load(p.template_file)
            if t.image.shape[0] > p.height_px or t.image.shape[1] > p.width_px:
                raise tm.TemplateError(f"{p.template_file}: template {t.size} larger than plane {p.name}'s frames")
            tpls.append(t)
        self.use_templates(tpls)

    def use_templates(self, tpls: Sequence[Any]) -> None:
        """Track with these robust templates (one per plane) from the next cycle on: the
        configured files at start-up, or the ones the operator built from the pre-operative clip."""
        from niuts_daemon.tracking.robust import PlaneTracker, TrackerParams

        trackers, flat = [], []
        for t in tpls:
            params = TrackerParams(
                min_correlation=max(0.3, self.cfg.target.min_correlation - 0.2),
                r_max_px=self.cfg.tracking.search_radius_px,
                max_jump_px=self.cfg.tracking.max_jump_px,
                reacquire_frames=self.cfg.tracking.reacquire_frames,
                min_bank_agreement=self.cfg.tracking.bank_agreement,
            )
            # In the closed loop the robot moves with the target, so image positions do not follow
            # the static pre-operative path: no path prior and constant-velocity prediction here
            # (breathing-pattern prediction is done in base coordinates, by the servo).
            params = dataclasses.replace(params, predict=False, refine_subpixel=t.method == "robust")
            trackers.append(
                PlaneTracker(t.image, t.mask, params, None, None, entries=t.entries(), offsets=t.entry_offsets())
            )
            flat.append(plain.Template(t.image, tuple(t.roi[:2])))
        self.robust = trackers
        self._robust_templates = tuple(flat)
        self.tracks = ()

    @property
    def kind(self) -> str:
        """What the planes are tracked with: ``robust`` templates or the ``first frame``'s ROI."""
        return "robust" if self.robust is not None else "first frame"

    @property
    def ready(self) -> bool:
        """A template for every plane (not still waiting to cut the first one)."""
        return self.robust is not None or (self.templates is not None and len(self.tracks) == self.planes)

    def template(self, i: int) -> plain.Template:
        """Plane i's template as locate and the early screen read it (``ready`` must hold)."""
        tpls = self._robust_templates if self.robust is not None else self.templates
        assert tpls is not None, "no template yet"
        return tpls[i]

    def track(self, i: int, f: Frame, prev: plain.PlaneTrack | None = None) -> plain.PlaneTrack:
        """Plane i's track on frame ``f``, from ``prev`` (default: the last committed track)."""
        if self.robust is not None:
            tr = self.robust[i]
            o = tr.step(f.image, f.t_capture)
            return plain.PlaneTrack(o.state, o.pos, o.score, tr.last if tr.last is not None else (0.0, 0.0))
        assert self.templates is not None, "no template yet"
        return plain.step(prev if prev is not None else self.tracks[i], f.image, self.templates[i], self.params)

    def commit(self, tracks: Sequence[plain.PlaneTrack]) -> None:
        """This cycle's tracks, one per plane (with robust templates, locate reads theirs)."""
        if self.robust is not None:
            self.templates = self._robust_templates
        self.tracks = tuple(tracks)

    def cut(self, frames: Sequence[Frame]) -> None:
        """Cut each plane's template from its ROI in these frames and start tracking there
        (ValueError when a ROI does not fit its frame)."""
        self.templates = tuple(plain.Template.from_roi(f.image, roi) for f, roi in zip(frames, self.rois, strict=True))
        self.tracks = tuple(plain.start(t) for t in self.templates)


def forecast_check(
    predictor: BreathingPredictor | None, t: float, est: TargetEstimate, limit_mm: float
) -> TargetEstimate:
    """``est``, distrusted when its target lies more than ``limit_mm`` from where the breathing
    predictor forecast it at t (capture time, s); unchanged without a ready, fresh forecast.

    Only a forecast from a recent trusted sample (within the predictor's ``max_gap_s``) judges:
    after a longer loss the pattern starts again from the re-acquired target, so a real change
    of the breathing pauses power for at most that gap, never for good."""
    if predictor is None or not est.trusted or est.target_mm is None or not predictor.ready or not predictor.t:
        return est
    gap = t - predictor.t[-1]
    if gap <= 0 or gap > predictor.max_gap_s:
        return est
    forecast = predictor.predict(gap)
    if forecast is None:
        return est
    d = float(np.linalg.norm(np.asarray(est.target_mm, dtype=float) - forecast))
    if d <= limit_mm:
        return est
    return dataclasses.replace(
        est,
        trusted=False,
        error_mm=None,
        why=f"target {d:.1f} mm from the breathing forecast (limit {limit_mm:g} mm)",
    )
