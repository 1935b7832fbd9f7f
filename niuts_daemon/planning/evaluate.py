"""Evaluating a treatment as Tang et al. do (section 4.3, eq. 8, Table 6, Fig. 12).

On each treatment plane: the planned region P (the segmented contour expanded by the plan's
margin), the segmented lesion L, and the actual treated region A, the union of the delivered
spots' ablation circles (the plan's ablation diameter, centred on where each spot was really
delivered). Then, per plane and over all planes:

* area of P and A (mm^2), their centroids and the centroid deviation |c_A - c_P| (mm);
* false-negative rate FNR = |P - A n P| / |P| (eq. 8) and the degree of completion 1 - FNR;
* the same FNR against the lesion L (what of the lesion itself went untreated);
* overshoot: P and A in polar coordinates about P's centroid, the radial difference
  r_A(angle) - r_P(angle) of their outer boundaries, every degree: mean and standard deviation.

A spot counts as delivered when its delivered irradiation time reaches ``min_fraction`` of its
planned duration (default: all of it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from niuts_daemon.planning.plan import RES_MM, Plan, PlanError, nearest_contour, plane_region


@dataclass(frozen=True)
class Delivered:
    """A delivered spot: where the focus really was, and for how long power was on."""

    focus_mm: tuple[float, float, float]
    delivered_s: float
    planned_s: float


@dataclass
class PlaneResult:
    """One plane's masks (raster at RES_MM, origin_xy) and figures."""

    z_mm: float
    origin_xy: np.ndarray
    planned: np.ndarray
    lesion: np.ndarray
    treated: np.ndarray
    spots_xy: np.ndarray
    contour_xy: np.ndarray
    figures: dict


@dataclass
class Evaluation:
    """Per-plane results and the totals over all planes."""

    planes: list[PlaneResult]
    totals: dict
    ablation_diameter_mm: float

    def to_json(self) -> dict:
        """Table 6's columns, per plane and in total."""
        return {"planes": [dict(z_mm=p.z_mm, **p.figures) for p in self.planes], "total": self.totals}


def delivered_from_file(path: str | Path, plan: Plan) -> list[Delivered]:
    """Delivered spots from ``{"spots": [{"focus_mm": [x, y, z], "delivered_s": s}, ...]}``.

    A spot without ``focus_mm`` is taken where the plan put it (same index), so a treatment
    record listing only delivered times per spot works too. The daemon's treatment record
    itself (JSON lines) is read too: its last ``delivered`` record (``plan_complete``,
    ``plan_aborted`` or ``plan_dropped``).
    """
    try:
        text = Path(path).read_text()
        try:
            doc = json.loads(text)
        except json.JSONDecodeError:  # a treatment record: one JSON object a line
            lines = [json.loads(x) for x in text.splitlines() if x.strip()]
            found = [x["delivered"] for x in lines if isinstance(x, dict) and isinstance(x.get("delivered"), dict)]
            if not found:
                raise KeyError("no line with a delivered record") from None
            doc = found[-1]
        out = []
        for i, s in enumerate(doc["spots"]):
            planned = plan.spots[i] if i < len(plan.spots) else None
            focus = s.get("focus_mm") or (planned.focus_mm if planned else None)
            if focus is None:
                raise PlanError(f"{path}: delivered spot {i} has no focus_mm and the plan has no spot {i}")
            out.append(
                Delivered(
                    tuple(float(v) for v in focus),  # type: ignore[arg-type]
                    float(s.get("delivered_s", 0.0)),
                    float(s.get("planned_s", planned.duration_s if planned else s.get("delivered_s", 0.0))),
                )
            )
        return out
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise PlanError(f"{path}: cannot read delivered spots: {exc}") from None


def _centroid(mask: np.ndarray, origin: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return origin + np.array([xs.mean(), ys.mean()]) * RES_MM if xs.size else np.full(2, np.nan)


def _radii(mask: np.ndarray, origin: np.ndarray, center: np.ndarray, r_max: float) -> np.ndarray:
    """Outer boundary radius (mm) of the mask along each whole-degree ray from center (0 if none)."""
    ang = np.radians(np.arange(360))
    r = np.arange(0.0, r_max, RES_MM / 2)
    px = (center[0] + np.outer(np.cos(ang), r) - origin[0]) / RES_MM
    py = (center[1] + np.outer(np.sin(ang), r) - origin[1]) / RES_MM
    h, w = mask.shape
    xi, yi = np.rint(px).astype(int), np.rint(py).astype(int)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    hit = np.zeros_like(ok)
    hit[ok] = mask[yi[ok], xi[ok]]
    last = np.where(hit.any(axis=1), r.size - 1 - np.argmax(hit[:, ::-1], axis=1), -1)
    return np.where(last >= 0, r[np.maximum(last, 0)], 0.0)


def evaluate(
    plan: Plan, contours: dict[int, np.ndarray], delivered: list[Delivered] | None = None, min_fraction: float = 1.0
) -> Evaluation:
    """Table 6 for a delivered plan against the segmentation (every spot as planned if delivered is None)."""
    if not plan.spots:
        raise PlanError("the plan has no spots")
    if delivered is None:
        delivered = [Delivered(s.focus_mm, s.duration_s, s.duration_s) for s in plan.spots]
    done = [d for d in delivered if d.delivered_s >= min_fraction * d.planned_s - 1e-9]
    d_abl = plan.params.ablation_diameter_mm
    pad = d_abl + plan.params.spacing_mm + 5.0
    results = []
    half = plan.params.plane_spacing_mm / 2
    for z in plan.planes_z_mm:
        contour = nearest_contour(contours, z)[:, :2]
        planned, org = plane_region(contour, plan.params.margin_mm, pad)
        lesion, _ = plane_region(contour, 0.0, pad + plan.params.margin_mm)
        treated = np.zeros_like(planned, dtype=np.uint8)
        xy = np.array([d.focus_mm[:2] for d in done if abs(d.focus_mm[2] - z) <= half]).reshape(-1, 2)
        for x, y in xy:
            c = (int(round((x - org[0]) / RES_MM)), int(round((y - org[1]) / RES_MM)))
            cv2.circle(treated, c, int(round(d_abl / 2 / RES_MM)), 1, -1)
        treated = treated.astype(bool)
        results.append(
            PlaneResult(float(z), org, planned, lesion, treated, xy, contour, _figures(planned, lesion, treated, org))
        )
    P = sum(float(r.planned.sum()) for r in results)
    miss = sum(float((r.planned & ~r.treated).sum()) for r in results)
    L = sum(float(r.lesion.sum()) for r in results)
    miss_l = sum(float((r.lesion & ~r.treated).sum()) for r in results)
    dev = [r.figures["centroid_deviation_mm"] for r in results]
    totals = {
        "planned_area_mm2": round(P * RES_MM**2, 2),
        "treated_area_mm2": round(sum(float(r.treated.sum()) for r in results) * RES_MM**2, 2),
        "fnr_percent": round(100 * miss / P, 3) if P else float("nan"),
        "completion_percent": round(100 * (1 - miss / P), 3) if P else float("nan"),
        "fnr_lesion_percent": round(100 * miss_l / L, 3) if L else float("nan"),
        "centroid_deviation_mm_max": round(max(dev), 3),
        "spots_delivered": len(done),
        "spots_planned": len(plan.spots),
    }
    return Evaluation(results, totals, d_abl)


def _figures(planned: np.ndarray, lesion: np.ndarray, treated: np.ndarray, org: np.ndarray) -> dict:
    cp, ca = _centroid(planned, org), _centroid(treated, org)
    p_area, miss = float(planned.sum()), float((planned & ~treated).sum())
    r_max = math.hypot(*planned.shape) * RES_MM
    over = _radii(treated, org, cp, r_max) - _radii(planned, org, cp, r_max)
    fnr = 100 * miss / p_area if p_area else float("nan")
    return {
        "planned_area_mm2": round(p_area * RES_MM**2, 2),
        "treated_area_mm2": round(float(treated.sum()) * RES_MM**2, 2),
        "planned_centroid_mm": [round(float(v), 3) for v in cp],
        "treated_centroid_mm": [round(float(v), 3) for v in ca],
        "centroid_deviation_mm": round(float(np.linalg.norm(ca - cp)), 3) if treated.any() else float("nan"),
        "fnr_percent": round(fnr, 3),
        "completion_percent": round(100 - fnr, 3),
        "fnr_lesion_percent": round(100 * float((lesion & ~treated).sum()) / max(float(lesion.sum()), 1.0), 3),
        "overshoot_mm_mean": round(float(over.mean()), 3),
        "overshoot_mm_std": round(float(over.std()), 3),
    }


def figure(ev: Evaluation, out: str | Path) -> None:
    """A figure like Tang's Fig. 12, one row per plane: (a) plan, (b) treated region, (c) comparison."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(ev.planes)
    fig, axes = plt.subplots(n, 3, figsize=(12, 4 * n), squeeze=False)
    for row, r in zip(axes, ev.planes, strict=True):
        h, w = r.planned.shape
        ext = (r.origin_xy[0], r.origin_xy[0] + w * RES_MM, r.origin_xy[1], r.origin_xy[1] + h * RES_MM)
        a, b, c = row
        a.contour(r.planned, levels=[0.5], colors="red", extent=ext, origin="lower")
        for x, y in r.spots_xy:
            a.add_patch(plt.Circle((x, y), ev.ablation_diameter_mm / 2, fill=False, color="tab:blue", lw=0.8))
        a.plot(r.spots_xy[:, 0], r.spots_xy[:, 1], ".", color="tab:green")
        a.set_title(f"(a) plan, z = {r.z_mm:.1f} mm: {len(r.spots_xy)} spots")
        b.imshow(r.treated, extent=ext, origin="lower", cmap="Greys", alpha=0.5)
        b.contour(r.lesion, levels=[0.5], colors="black", extent=ext, origin="lower")
        b.contour(r.treated, levels=[0.5], colors="tab:orange", extent=ext, origin="lower")
        b.set_title("(b) treated region (orange), lesion (black)")
        rgb = np.zeros((h, w, 3))
        rgb[r.planned & r.treated] = (1, 1, 1)
        rgb[r.treated & ~r.planned] = (0, 0.7, 0)
        rgb[r.planned & ~r.treated] = (1, 0, 1)
        c.imshow(rgb, extent=ext, origin="lower")
        f = r.figures
        c.set_title(
            f"(c) FNR {f['fnr_percent']:.2f} %, centroid dev. {f['centroid_deviation_mm']:.2f} mm,\n"
            f"overshoot {f['overshoot_mm_mean']:.1f} +- {f['overshoot_mm_std']:.1f} mm"
        )
        for ax in row:
            ax.set_aspect("equal")
            ax.set_xlabel("base x (mm)")
            ax.set_ylabel("base y (mm)")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
