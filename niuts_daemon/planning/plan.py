"""Treatment plans for the 5-DOF robot in base coordinates (Tang et al. 3.6): spots filling the
lesion on treatment planes, a beam pose per spot, checked reachable, ordered for short travel.

1. Treatment planes are planes of constant base z (parallel to the coronal plane, the beam
   perpendicular to them, as in the paper): given, or spread through the lesion's height one
   per ``plane_spacing_mm`` (about one focal-spot length, ~10 mm), at the middle of each layer.
2. On each plane the nearest segmented contour, expanded by ``margin_mm``, is the planned
   region; it is filled by a square grid of spots ``spacing_mm`` apart (Tang: 5.0 mm ablation
   circles, 3.5 mm spacing, so neighbouring circles overlap and cover the square between them),
   centred on the region's centroid. A region too small for any grid point gets one spot at
   its centroid. Where the grid's circles leave the rim of the region uncovered (between two
   edge spots), extra spots go into the largest gaps until at most 1 % is uncovered
   (``fill_gaps``; off gives Tang's plain grid).
3. Every spot gets the pose (theta, x, y, z, phi) of the 5-DOF model: the focus at the spot,
   the beam at ``theta_deg`` in the mechanism plane turned by ``phi_deg`` (J1). The inverse
   kinematics with Table 2's joint ranges must accept it, or the plan is refused with
   :class:`PlanError` naming the spot and the kinematics' reason (the joint or link).
4. Planes go far to near along the beam (the deepest layer first, so that near-field lesions
   do not shadow it); within a plane the spots are ordered nearest-neighbour first and then
   improved by 2-opt on the focus path.

The plan file (TOML, ``format = "niuts-absolute-plan"``, ``version = 1``) holds absolute spots
in the base frame; today's relative plans (offsets from a tracked target, no ``format`` key)
are a different file for the NIUTS tracking workflow and stay as they are.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from niuts_daemon.errors import Unreachable

FORMAT = "niuts-absolute-plan"
VERSION = 1
RES_MM = 0.1  # raster resolution of planned regions


class PlanError(ValueError):
    """A plan that cannot be made or read, with the reason (and the spot where one is at fault)."""


@dataclass(frozen=True)
class PlanParams:
    """How spots are laid out and delivered (mm, deg, s, fraction of full scale)."""

    ablation_diameter_mm: float = 5.0
    spacing_mm: float = 3.5
    margin_mm: float = 1.0
    planes_z_mm: tuple[float, ...] | None = None
    plane_spacing_mm: float = 10.0
    theta_deg: float = 90.0
    phi_deg: float = 0.0
    level: float = 0.5
    duration_s: float = 3.0
    cooling_s: float = 6.0
    fill_gaps: bool = True  # add spots where the grid leaves the region's rim uncovered

    def __post_init__(self) -> None:
        for name in ("ablation_diameter_mm", "spacing_mm", "plane_spacing_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.margin_mm < 0:
            raise ValueError(f"margin_mm must be >= 0, got {self.margin_mm}")
        if not 0.0 <= self.level <= 1.0:
            raise ValueError(f"level is a fraction of full scale in [0, 1], got {self.level}")
        if self.duration_s <= 0 or self.cooling_s < 0:
            raise ValueError(f"duration_s must be > 0 and cooling_s >= 0, got {self.duration_s}, {self.cooling_s}")


@dataclass(frozen=True)
class Spot:
    """One planned spot: where, from where, how much."""

    plane: int
    focus_mm: tuple[float, float, float]
    pose: tuple[float, float, float, float, float]  # theta deg, x, y, z mm (mechanism frame), phi deg
    joints: tuple[float, ...]  # the robot's joint values: 5 for the 5-DOF robot (3 for the xyz stage in the daemon)
    beam: tuple[float, float, float]  # unit vector, base frame, from the transducer to the focus
    level: float
    duration_s: float
    cooling_s: float


@dataclass
class Plan:
    """An absolute plan: spots in order, the planes and the parameters that made them."""

    name: str
    params: PlanParams
    planes_z_mm: tuple[float, ...]
    spots: list[Spot] = field(default_factory=list)
    volume: str = ""  # the planning scan the spots were planned on (its path; "" when not known)

    @property
    def travel_mm(self) -> float:
        """Length of the focus path through the spots in order."""
        f = np.array([s.focus_mm for s in self.spots])
        return float(np.linalg.norm(np.diff(f, axis=0), axis=1).sum()) if len(f) > 1 else 0.0


def plane_region(contour_xy: np.ndarray, margin_mm: float, pad_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(mask, origin_xy) rasterised at RES_MM: the contour's inside expanded by margin_mm."""
    lo = contour_xy.min(axis=0) - margin_mm - pad_mm
    hi = contour_xy.max(axis=0) + margin_mm + pad_mm
    w, h = (int(math.ceil(v)) + 1 for v in (hi - lo) / RES_MM)
    # fillPoly counts every pixel the outline touches (half a pixel too much all round), so draw
    # at 4x and keep the pixels at least half covered
    big = np.zeros((4 * h, 4 * w), np.uint8)
    pts = np.rint(((contour_xy - lo) / RES_MM * 4 + 1.5) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(big, [pts], 1, lineType=cv2.LINE_8, shift=4)
    inside = (big.reshape(h, 4, w, 4).mean(axis=(1, 3)) >= 0.5).astype(np.uint8)
    if margin_mm > 0:
        dist = cv2.distanceTransform((1 - inside).astype(np.uint8), cv2.DIST_L2, 5)
        inside = (dist <= margin_mm / RES_MM).astype(np.uint8)
    return inside.astype(bool), lo


def auto_planes(contours: dict[int, np.ndarray], spacing_mm: float) -> tuple[float, ...]:
    """Planes through the lesion's height, one per spacing_mm, each at the middle of its layer."""
    zs = np.array([c[:, 2].mean() for c in contours.values()])
    lo, hi = float(zs.min()), float(zs.max())
    n = max(1, math.ceil((hi - lo) / spacing_mm - 1e-9))
    return tuple(lo + (i + 0.5) * (hi - lo) / n for i in range(n))


def nearest_contour(contours: dict[int, np.ndarray], z: float) -> np.ndarray:
    """The segmented contour whose slice is nearest to height z."""
    return min(contours.values(), key=lambda c: abs(float(c[:, 2].mean()) - z))


def grid_spots(mask: np.ndarray, origin_xy: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(n, 2) grid points (mm) inside the region, the grid centred on its centroid."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return np.zeros((0, 2))
    c = origin_xy + np.array([xs.mean(), ys.mean()]) * RES_MM
    h, w = mask.shape
    span = np.array([w, h]) * RES_MM
    n = np.ceil(span / spacing_mm).astype(int) + 1
    gx = c[0] + spacing_mm * np.arange(-n[0], n[0] + 1)
    gy = c[1] + spacing_mm * np.arange(-n[1], n[1] + 1)
    g = np.stack(np.meshgrid(gx, gy, indexing="xy"), axis=-1).reshape(-1, 2)
    ij = np.rint((g - origin_xy) / RES_MM).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
    g, ij = g[ok], ij[ok]
    keep = mask[ij[:, 1], ij[:, 0]]
    return g[keep] if keep.any() else c[None, :]


def fill_gaps(
    mask: np.ndarray, origin_xy: np.ndarray, spots_xy: np.ndarray, diameter_mm: float, target: float = 0.01
) -> np.ndarray:
    """Add spots where the grid's circles leave the region uncovered (a thin rim between grid
    points at the edge), largest gap first, until at most ``target`` of the region is uncovered."""
    r_px = int(round(diameter_mm / 2 / RES_MM))
    covered = np.zeros(mask.shape, np.uint8)

    def draw(xy: np.ndarray) -> None:
        for x, y in xy:
            c = (int(round((x - origin_xy[0]) / RES_MM)), int(round((y - origin_xy[1]) / RES_MM)))
            cv2.circle(covered, c, r_px, 1, -1)

    draw(spots_xy)
    out = [tuple(p) for p in spots_xy]
    total = float(mask.sum())
    min_px = max(1, int(0.02 * np.pi * r_px * r_px))  # gaps under 2 % of a spot's area are left
    for _ in range(4 * len(out) + 4):
        gap = (mask & (covered == 0)).astype(np.uint8)
        if total == 0 or gap.sum() <= target * total:
            break
        n, lab, stats, cents = cv2.connectedComponentsWithStats(gap, connectivity=8)
        if n <= 1:
            break
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if stats[big, cv2.CC_STAT_AREA] < min_px:
            break
        ys, xs = np.nonzero(lab == big)
        j = int(np.argmin((xs - cents[big][0]) ** 2 + (ys - cents[big][1]) ** 2))  # a gap pixel nearest its centroid
        p = origin_xy + np.array([xs[j], ys[j]]) * RES_MM
        out.append((float(p[0]), float(p[1])))
        draw(p[None, :])
    return np.array(out).reshape(-1, 2)


def order_short(points: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """An order of the points for a short open path: nearest neighbour, then 2-opt."""
    n = len(points)
    if n <= 2:
        return np.arange(n)
    first = (
        int(np.argmin(np.linalg.norm(points - start, axis=1)))
        if start is not None
        else int(np.lexsort(points.T[::-1])[0])
    )
    left = set(range(n)) - {first}
    route = [first]
    while left:
        last = points[route[-1]]
        nxt = min(left, key=lambda j: float(np.linalg.norm(points[j] - last)))
        route.append(nxt)
        left.remove(nxt)
    r = np.array(route)
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    improved = True
    while improved:
        improved = False
        for i in range(0, n - 2):
            for j in range(i + 2, n):
                a, b = r[i], r[i + 1]
                c = r[j]
                dd = r[j + 1] if j + 1 < n else None
                old = d[a, b] + (d[c, dd] if dd is not None else 0.0)
                new = d[a, c] + (d[b, dd] if dd is not None else 0.0)
                if new < old - 1e-9:
                    r[i + 1 : j + 1] = r[i + 1 : j + 1][::-1]
                    improved = True
    return r


def make_plan(contours: dict[int, np.ndarray], params: PlanParams, kinematics=None, name: str = "breast-1") -> Plan:
    """The plan for a segmented lesion; PlanError names the spot and the reason if a pose is unreachable."""
    if not contours:
        raise PlanError("the segmentation has no contours")
    if kinematics is None:
        from niuts_daemon.robot import five_dof

        kinematics = five_dof.FiveDofParallel(five_dof.robot())
    planes = params.planes_z_mm or auto_planes(contours, params.plane_spacing_mm)
    t, p = math.radians(params.theta_deg), math.radians(params.phi_deg)
    beam = np.array([math.cos(p) * math.cos(t), math.sin(p) * math.cos(t), math.sin(t)])
    # deepest first: the plane farthest along the beam
    plane_order = sorted(range(len(planes)), key=lambda i: -beam[2] * planes[i])
    plan = Plan(name, replace(params, planes_z_mm=tuple(float(z) for z in planes)), tuple(float(z) for z in planes))
    last = None
    for pi in plane_order:
        z = float(planes[pi])
        mask, org = plane_region(nearest_contour(contours, z)[:, :2], params.margin_mm, params.spacing_mm)
        xy = grid_spots(mask, org, params.spacing_mm)
        if params.fill_gaps:
            xy = fill_gaps(mask, org, xy, params.ablation_diameter_mm)
        order = order_short(xy, last)
        for j in order:
            x, y = (float(v) for v in xy[j])
            pose = (
                params.theta_deg,
                math.cos(p) * x + math.sin(p) * y,
                -math.sin(p) * x + math.cos(p) * y,
                z,
                params.phi_deg,
            )
            try:
                q = kinematics.inverse(pose)
            except Unreachable as exc:
                raise PlanError(
                    f"spot {len(plan.spots)} (plane {pi}, focus ({x:.2f}, {y:.2f}, {z:.2f}) mm, theta "
                    f"{params.theta_deg:g} deg, phi {params.phi_deg:g} deg) is unreachable: {exc}"
                ) from None
            plan.spots.append(
                Spot(
                    pi,
                    (x, y, z),
                    tuple(float(v) for v in pose),  # type: ignore[arg-type]
                    tuple(float(v) for v in q),
                    tuple(float(v) for v in beam),  # type: ignore[arg-type]
                    params.level,
                    params.duration_s,
                    params.cooling_s,
                )
            )
        if len(order):
            last = xy[order[-1]]
    return plan


def write_plan(path: str | Path, plan: Plan) -> None:
    """Write the absolute plan file (TOML)."""
    import tomli_w

    prm = {k: v for k, v in asdict(plan.params).items() if k != "planes_z_mm"}
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "frame": "base",
        "name": plan.name,
        "planes_z_mm": [float(z) for z in plan.planes_z_mm],
        "travel_mm": round(plan.travel_mm, 3),
        **({"volume": plan.volume} if plan.volume else {}),
        "params": prm,
        "spots": [
            {
                "plane": s.plane,
                "focus_mm": list(s.focus_mm),
                "pose": list(s.pose),
                "joints": list(s.joints),
                "beam": list(s.beam),
                "level": s.level,
                "duration_s": s.duration_s,
                "cooling_s": s.cooling_s,
            }
            for s in plan.spots
        ],
    }
    Path(path).write_text(tomli_w.dumps(doc))


def read_plan(path: str | Path) -> Plan:
    """Read an absolute plan file; PlanError names the file and the problem (a relative plan included)."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise PlanError(f"{path}: cannot read a plan: {exc}") from None
    if doc.get("format") != FORMAT:
        raise PlanError(f"{path}: not an absolute plan (format {doc.get('format')!r}; relative plans are for ctl plan)")
    if doc.get("version") != VERSION:
        raise PlanError(f"{path}: absolute plan version {doc.get('version')!r}, this reader knows {VERSION}")
    try:
        params = PlanParams(**doc["params"], planes_z_mm=tuple(doc["planes_z_mm"]))
        spots = [
            Spot(
                int(s["plane"]),
                tuple(s["focus_mm"]),
                tuple(s["pose"]),
                tuple(s["joints"]),
                tuple(s["beam"]),
                float(s["level"]),
                float(s["duration_s"]),
                float(s["cooling_s"]),
            )
            for s in doc["spots"]
        ]
    except (KeyError, TypeError, ValueError) as exc:
        raise PlanError(f"{path}: bad plan field: {exc}") from None
    return Plan(str(doc.get("name", "")), params, tuple(doc["planes_z_mm"]), spots, str(doc.get("volume", "")))
