"""The calibration chain as one versioned file, and why arming must be refused.

``B_xi_U = B_xi_E . E_xi_P . P_xi_I . I_xi_U`` (breast paper eq. 5). The chain file (JSON)
holds every calibrated transform of it, each with its method, date, the hashes of the files it
was computed from, and its residuals:

* ``planes.<name>.image_to_probe`` (``P_xi_I``, rigid) and ``planes.<name>.spacing_mm``
  (``I_xi_U``), from ``niuts calibrate probe``: PLUS's ImageToProbe carries the pixel scale in
  its columns; it is split into the column norms and the nearest rotation, and the split's
  largest effect on any image corner is kept as ``rigid_split_mm``;
* ``probe_to_ee`` (``E_xi_P``), from ``niuts calibrate hand-eye``;
* ``B_xi_E`` is the robot's forward kinematics, not a calibration: it is not in the file.

``niuts calibrate chain`` builds it from those reports; :func:`load` validates it (every
problem named); :class:`ChainGuard` remembers its hash at start-up and :meth:`ChainGuard.refusals`
says, each reason named, why arming must be refused: the file is missing, unreadable or
invalid, changed since start-up, older than the configured age, lacks a plane, or a residual
is over its configured limit.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from niuts_daemon.errors import NiutsError

FORMAT = "niuts-calibration-chain"
VERSION = 1


class ChainError(NiutsError):
    """A chain file that cannot be used; ``problems`` names each thing wrong."""

    def __init__(self, path: str, problems: list[str]):
        self.path = path
        self.problems = list(problems)
        super().__init__(f"{path}: invalid calibration chain: " + "; ".join(self.problems))


@dataclass(frozen=True)
class ChainLimits:
    """What the daemon accepts (the ``[calibration]`` configuration)."""

    max_age_days: float = 365.0
    max_validation_3d_mm: float = 2.0
    max_hand_eye_residual_mm: float = 1.0
    max_hand_eye_residual_deg: float = 0.5


@dataclass
class Chain:
    """A validated chain file: its hash, creation time and transforms."""

    path: Path
    sha256: str
    created: dt.datetime
    data: dict = field(repr=False)

    def image_to_probe(self, plane: str) -> np.ndarray:
        """P_xi_I of a plane (rigid, 4x4)."""
        return np.array(self.data["planes"][plane]["image_to_probe"]["matrix"], float)

    def spacing_mm(self, plane: str) -> list[float]:
        """I_xi_U of a plane: pixel size (u, v), mm/px."""
        return [float(v) for v in self.data["planes"][plane]["spacing_mm"]]

    def probe_to_ee(self) -> np.ndarray:
        """E_xi_P (rigid, 4x4)."""
        return np.array(self.data["probe_to_ee"]["matrix"], float)

    def residuals(self) -> dict[str, float]:
        """Every residual by its path in the file."""
        out = {}
        for name, p in self.data["planes"].items():
            for k, v in p["image_to_probe"]["residuals"].items():
                out[f"planes.{name}.image_to_probe.{k}"] = float(v)
        for k, v in self.data["probe_to_ee"]["residuals"].items():
            out[f"probe_to_ee.{k}"] = float(v)
        return out


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def split_scale(m: np.ndarray, width: int, height: int) -> tuple[np.ndarray, list[float], float]:
    """PLUS ImageToProbe -> (rigid 4x4, [sx, sy] mm/px, largest corner difference mm of the split)."""
    sx, sy = float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1]))
    a = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
    u, _, vt = np.linalg.svd(a)
    r = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    rigid = np.eye(4)
    rigid[:3, :3], rigid[:3, 3] = r, m[:3, 3]
    corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], float)
    worst = 0.0
    for x, y in corners:
        a_pt = m @ np.array([x, y, 0, 1.0])
        b_pt = rigid @ np.array([x * sx, y * sy, 0, 1.0])
        worst = max(worst, float(np.linalg.norm(a_pt[:3] - b_pt[:3])))
    return rigid, [sx, sy], worst


def build(probe_reports: dict[str, str | Path], hand_eye_report: str | Path, now: dt.datetime | None = None) -> dict:
    """A chain file's content from ``niuts calibrate probe`` reports (one per plane) and a hand-eye report."""
    planes = {}
    for name, path in probe_reports.items():
        rep = json.loads(Path(path).read_text())
        m = np.array(rep["image_to_probe"], float)
        w, h = rep.get("image_size_px", [0, 0])
        rigid, sp, split = split_scale(m, int(w), int(h))
        planes[name] = {
            "image_to_probe": {
                "matrix": rigid.tolist(),
                "matrix_with_scale": m.tolist(),
                "method": rep.get("method", "N-wire"),
                "date": rep["date"],
                "inputs": rep["inputs"] | {"report": {"path": str(path), "sha256": file_sha256(path)}},
                "residuals": {
                    "validation_3d_mm": rep["validation_3d_mm"]["mean"],
                    "calibration_3d_mm": rep["calibration_3d_mm"]["mean"],
                    "rigid_split_mm": split,
                },
            },
            "spacing_mm": sp,
        }
    he = json.loads(Path(hand_eye_report).read_text())
    return {
        "format": FORMAT,
        "version": VERSION,
        "created": (now or dt.datetime.now(dt.UTC)).isoformat(timespec="seconds"),
        "planes": planes,
        "probe_to_ee": {
            "matrix": he["marker_to_ee"],
            "method": f"hand-eye AX = XB ({he['method']})",
            "date": he["date"],
            "inputs": he.get("inputs", {})
            | {"report": {"path": str(hand_eye_report), "sha256": file_sha256(hand_eye_report)}},
            "residuals": he["residuals"],
        },
    }


def _check_matrix(m, where: str, problems: list[str]) -> None:
    try:
        a = np.asarray(m, float)
    except (TypeError, ValueError):
        problems.append(f"{where}: not a matrix of numbers")
        return
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        problems.append(f"{where}: expected a finite 4x4 matrix, got shape {a.shape}")
        return
    r = a[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0 or not np.allclose(a[3], [0, 0, 0, 1]):
        problems.append(f"{where}: not a rigid transform")


def _check_entry(e, where: str, problems: list[str]) -> None:
    if not isinstance(e, dict):
        problems.append(f"{where}: missing")
        return
    _check_matrix(e.get("matrix"), f"{where}.matrix", problems)
    for k in ("method", "date"):
        if not isinstance(e.get(k), str) or not e.get(k):
            problems.append(f"{where}.{k}: missing")
    ins = e.get("inputs")
    if not isinstance(ins, dict) or not ins:
        problems.append(f"{where}.inputs: missing (the files it was computed from, with their sha256)")
    else:
        for k, v in ins.items():
            if isinstance(v, dict) and "sha256" in v and not (isinstance(v["sha256"], str) and len(v["sha256"]) == 64):
                problems.append(f"{where}.inputs.{k}.sha256: not a SHA-256 hex digest")
    res = e.get("residuals")
    if not isinstance(res, dict) or not all(isinstance(v, int | float) and np.isfinite(v) for v in res.values()):
        problems.append(f"{where}.residuals: missing or not numbers")


def validate(data, path: str = "<chain>") -> dt.datetime:
    """Check a chain's content; return its creation time or raise ChainError naming every problem."""
    problems: list[str] = []
    if not isinstance(data, dict):
        raise ChainError(path, ["not a JSON object"])
    if data.get("format") != FORMAT:
        problems.append(f"format: expected {FORMAT!r}, got {data.get('format')!r}")
    if data.get("version") != VERSION:
        problems.append(f"version: expected {VERSION}, got {data.get('version')!r}")
    created = None
    try:
        created = dt.datetime.fromisoformat(str(data.get("created")))
        if created.tzinfo is None:
            problems.append("created: the time has no UTC offset")
    except ValueError:
        problems.append(f"created: not an ISO 8601 time: {data.get('created')!r}")
    planes = data.get("planes")
    if not isinstance(planes, dict) or not planes:
        problems.append("planes: no plane calibrated")
    else:
        for name, p in planes.items():
            _check_entry(
                p.get("image_to_probe") if isinstance(p, dict) else None, f"planes.{name}.image_to_probe", problems
            )
            sp = p.get("spacing_mm") if isinstance(p, dict) else None
            if not (
                isinstance(sp, list) and len(sp) == 2 and all(isinstance(v, int | float) and 0 < v <= 5 for v in sp)
            ):
                problems.append(f"planes.{name}.spacing_mm: expected two pixel sizes in (0, 5] mm")
    _check_entry(data.get("probe_to_ee"), "probe_to_ee", problems)
    if problems:
        raise ChainError(path, problems)
    assert created is not None
    return created


def load(path: str | Path) -> Chain:
    """Read and validate a chain file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ChainError(str(path), [f"cannot read: {exc.strerror}"]) from None
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ChainError(str(path), [f"not valid JSON: {exc}"]) from None
    created = validate(data, str(path))
    return Chain(path, hashlib.sha256(raw).hexdigest(), created, data)


def residual_problems(chain: Chain, limits: ChainLimits) -> list[str]:
    """Each residual over its limit, named."""
    out = []
    for name, p in chain.data["planes"].items():
        v = float(p["image_to_probe"]["residuals"].get("validation_3d_mm", np.inf))
        if v > limits.max_validation_3d_mm:
            out.append(
                f"planes.{name}.image_to_probe validation 3-D error {v:.3f} mm is over the limit {limits.max_validation_3d_mm} mm"
            )
    r = chain.data["probe_to_ee"]["residuals"]
    for key, lim, unit in (
        ("tracker_mm", limits.max_hand_eye_residual_mm, "mm"),
        ("tracker_deg", limits.max_hand_eye_residual_deg, "deg"),
    ):
        v = float(r.get(key, np.inf))
        if v > lim:
            out.append(f"probe_to_ee hand-eye residual {v:.3f} {unit} is over the limit {lim} {unit}")
    return out


class ChainGuard:
    """The chain the daemon started with, and the reasons, if any, it must not arm now."""

    def __init__(self, path: str | Path, limits: ChainLimits, planes: list[str]):
        self.path = Path(path)
        self.limits = limits
        self.planes = list(planes)
        self.chain: Chain | None = None
        self.startup_problem: str | None = None
        try:
            self.chain = load(self.path)
        except ChainError as exc:
            self.startup_problem = str(exc)

    @property
    def sha256(self) -> str | None:
        """The hash of the file as loaded at start-up (None if it could not be loaded)."""
        return self.chain.sha256 if self.chain else None

    def refusals(self, now: dt.datetime | None = None) -> list[str]:
        """Every reason arming must be refused now; empty when the chain may be used."""
        now = now or dt.datetime.now(dt.UTC)
        if not self.path.exists():
            return [f"calibration file {self.path} is missing"]
        if self.chain is None:
            return [f"calibration file could not be used at start-up: {self.startup_problem}"]
        out = []
        try:
            current = file_sha256(self.path)
        except OSError as exc:
            return [f"calibration file {self.path} cannot be read: {exc.strerror}"]
        if current != self.chain.sha256:
            out.append(
                f"calibration file {self.path} changed since start-up "
                f"(sha256 {self.chain.sha256[:12]}... now {current[:12]}...): restart the daemon to use it"
            )
        age = (now - self.chain.created).total_seconds() / 86400.0
        if age > self.limits.max_age_days:
            out.append(
                f"calibration is {age:.1f} days old (created {self.chain.created.isoformat()}), "
                f"over the limit of {self.limits.max_age_days:g} days"
            )
        missing = [p for p in self.planes if p not in self.chain.data["planes"]]
        if missing:
            out.append(f"calibration file has no image_to_probe for plane(s) {missing}")
        out.extend(residual_problems(self.chain, self.limits))
        return out


def apply_to_config(cfg, chain: Chain):
    """The configuration with the chain's transforms in place of the typed-in ones (planes the chain has)."""
    planes = [
        p.model_copy(
            update={"image_to_probe": chain.image_to_probe(p.name).tolist(), "spacing_mm": chain.spacing_mm(p.name)}
        )
        if p.name in chain.data["planes"]
        else p
        for p in cfg.imaging.planes
    ]
    imaging = cfg.imaging.model_copy(update={"planes": planes, "probe_to_ee": chain.probe_to_ee().tolist()})
    return cfg.model_copy(update={"imaging": imaging})


def guard_for(cfg):
    """(configuration to run with, guard or None) for a daemon configuration's ``[calibration]`` section.

    With ``calibration.file`` set, the file is loaded and, when valid, its transforms replace the
    typed-in ones; the guard then decides arming. Without a file the guard refuses arming only
    when ``calibration.required`` is set (the treatment PC); the simulator runs on typed-in matrices.
    """
    c = cfg.calibration
    planes = [p.name for p in cfg.imaging.planes]
    if not c.file:
        return cfg, (_Unconfigured() if c.required else None)
    limits = ChainLimits(
        c.max_age_days, c.max_validation_3d_mm, c.max_hand_eye_residual_mm, c.max_hand_eye_residual_deg
    )
    guard = ChainGuard(c.file, limits, planes)
    if guard.chain is not None and not [p for p in planes if p not in guard.chain.data["planes"]]:
        cfg = apply_to_config(cfg, guard.chain)
    return cfg, guard


class _Unconfigured:
    """The guard when a chain is required but none is configured."""

    chain = None
    sha256 = None
    path = None

    def refusals(self, now: dt.datetime | None = None) -> list[str]:
        return ["no calibration file configured (calibration.file) and calibration.required is set"]


def record_fields(guard) -> dict:
    """What the treatment record keeps about the chain in use."""
    if guard is None:
        return {"file": None, "sha256": None, "note": "typed-in matrices of the configuration"}
    return {
        "file": str(guard.path) if guard.path else None,
        "sha256": guard.sha256,
        "created": guard.chain.created.isoformat() if guard.chain else None,
        "refusals": guard.refusals(),
    }
