"""The control socket's protocol: newline-delimited JSON, one request per line, each answered
with one reply line carrying the request's ``id`` (``watch`` and long operations also send
``event`` / ``progress`` lines with that id before, or instead of, the end).

Request::

    {"id": 7, "cmd": "arm"}
    {"id": "a", "cmd": "plan", "spots": [{"offset_mm": [0, 0, 0], "level": 0.5, "dwell_s": 3}]}
    {"id": "b", "cmd": "plan", "format": "niuts-absolute-plan", "version": 1, "name": "breast-1",
     "spots": [{"focus_mm": [20, -2, 300], "pose": [90, 20, -2, 300, 0], "level": 0.5, "duration_s": 3,
                "cooling_s": 6}]}

Reply::

    {"id": 7, "ok": true, "result": {...}}
    {"id": 7, "ok": false, "error": {"code": "refused", "message": "..."}}

:func:`parse_request` is pure: bytes in, a validated request (a pydantic model) or a
:class:`RequestError` out, whatever the bytes are (it is fuzzed with Hypothesis).
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, field_validator, model_validator

from niuts_daemon.errors import OperatorError

Id = Annotated[str, Field(max_length=64)] | Annotated[int, Field(ge=-(2**53), le=2**53)] | None


class _Req(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    id: Id = None


class Status(_Req):
    """The daemon's state now (mode, power, faults, planes, servo error), answered at once."""

    cmd: Literal["status"]


class Watch(_Req):
    """A stream of status events at ``hz`` until the connection closes or ``unwatch``."""

    cmd: Literal["watch"]
    hz: float = Field(5.0, ge=0.2, le=30.0)


class Unwatch(_Req):
    """End this connection's ``watch`` stream."""

    cmd: Literal["unwatch"]


Roi = Annotated[list[Annotated[int, Field(ge=0, le=10000)]], Field(min_length=4, max_length=4)]


class Template(_Req):
    """Record the pre-operative clip (the target still, the patient breathing freely) and build
    the robust template of every plane from it (NIUTS steps 1-3)."""

    cmd: Literal["template"]
    seconds: float = Field(30.0, ge=2.0, le=120.0)
    rois: list[Roi] | None = Field(None, description="x, y, w, h per plane; default the configured ROIs")


class Track(_Req):
    """Start (``on``) or stop tracking the target; stopping it stops irradiation too."""

    cmd: Literal["track"]
    on: bool


class Follow(_Req):
    """Start (``on``, every drive enabled first) or stop following the target with the
    robot; refused while armed or irradiating."""

    cmd: Literal["follow"]
    on: bool


class Arm(_Req):
    """DISARMED -> ARMED: the first of the two steps to irradiation (operators only)."""

    cmd: Literal["arm"]


class Fire(_Req):
    """ARMED -> IRRADIATING: the second step; the plan (if any) runs from its current spot."""

    cmd: Literal["fire"]


class Stop(_Req):
    """Accepted in every state, answered before anything else queued: power off, disarm, end the
    plan's irradiation, drop queued commands. Tracking and following go on."""

    cmd: Literal["stop"]


class Acknowledge(_Req):
    """Clear the latched faults (never re-energises) and bring faulted devices back."""

    cmd: Literal["acknowledge"]


class Spot(BaseModel):
    """One spot of a treatment plan: where (relative to the tracked target), how strong, how long."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)
    offset_mm: Annotated[list[float], Field(min_length=3, max_length=3)] = Field(
        description="the spot relative to the tracked target, base frame, mm"
    )
    level: float = Field(gt=0.0, le=1.0, description="HIFU level, fraction of the calibrated full scale")
    dwell_s: float = Field(gt=0.0, le=600.0, description="irradiation time at the spot (counted only while on), s")

    @model_validator(mode="before")
    @classmethod
    def _no_bool_numbers(cls, data):
        from drivers.settings import reject_bool_numbers

        return reject_bool_numbers(cls, data)

    @field_validator("offset_mm")
    @classmethod
    def _finite_and_near(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) and abs(x) <= 30.0 for x in v):
            raise ValueError("every offset must be finite and within 30 mm of the target")
        return v


class Plan(_Req):
    """Load a treatment plan: its ``name`` and its spots, irradiated in order (refused unless
    DISARMED)."""

    cmd: Literal["plan"]
    name: Annotated[str, Field(max_length=200)] = "plan"
    spots: Annotated[list[Spot], Field(min_length=1, max_length=1000)]


ABSOLUTE = "niuts-absolute-plan"  # niuts_daemon.planning.plan.FORMAT (not imported: this module stays light)
Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1000.0, le=1000.0)]


class AbsoluteSpot(BaseModel):
    """One spot of an absolute plan (``niuts plan make``'s file): where in the base frame, how
    strong, how long, the cooling after; the 5-DOF robot's pose (and joints, checked against it)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)
    focus_mm: Annotated[list[Coord], Field(min_length=3, max_length=3)] = Field(description="base frame, mm")
    level: float = Field(gt=0.0, le=1.0, description="HIFU level, fraction of the calibrated full scale")
    duration_s: float = Field(gt=0.0, le=600.0, description="irradiation time (counted only while on), s")
    cooling_s: float = Field(0.0, ge=0.0, le=3600.0, description="wait after the spot, s")
    pose: Annotated[list[Coord], Field(min_length=5, max_length=5)] | None = Field(
        None, description="theta, x, y, z, phi (deg, mm, deg): the 5-DOF robot's"
    )
    joints: Annotated[list[Coord], Field(min_length=1, max_length=8)] | None = None
    plane: Annotated[int, Field(ge=0, le=10000)] = 0

    @model_validator(mode="before")
    @classmethod
    def _no_bool_numbers(cls, data):
        from drivers.settings import reject_bool_numbers

        return reject_bool_numbers(cls, data)


class AbsolutePlan(_Req):
    """Load an absolute plan (``format = "niuts-absolute-plan"``, version 1, spots in the base
    frame, for a static target): each spot checked against the configured robot (refused
    naming the spot and the joint); refused unless DISARMED."""

    cmd: Literal["plan"]
    format: Literal["niuts-absolute-plan"]
    version: Literal[1] = 1
    name: Annotated[str, Field(max_length=200)] = "plan"
    spots: Annotated[list[AbsoluteSpot], Field(min_length=1, max_length=1000)]
    volume: Annotated[str, Field(max_length=4096)] | None = Field(
        None,
        description="the planning scan (.nrrd or .mha, an absolute path on the daemon's machine): each spot's "
        "live image is checked against it before power",
    )


class PlanRecord(_Req):
    """The absolute plan's delivered record so far: per spot the mean focus while power was on
    and the delivered seconds (what ``niuts plan evaluate --delivered`` reads)."""

    cmd: Literal["plan_record"]


class Record(_Req):
    """Start (``on``) or stop the session recording (HDF5, written off the cycle)."""

    cmd: Literal["record"]
    on: bool


Speed = Annotated[float, Field(gt=0.0, le=10000.0)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Motion(_Req):
    speed: Speed | None = Field(
        None, description="a lower path speed: mm/s of the focus, deg/s of a turn, or the joint's units/s"
    )


class Home(_Motion):
    """Every joint to the configured home (a straight line in joint space); DISARMED, not following."""

    cmd: Literal["home"]


class Jog(_Motion):
    """One joint (by name) by ``distance`` (mm or deg), or the focus by ``distance`` mm along
    the base axis x, y or z with the beam's orientation kept."""

    cmd: Literal["jog"]
    axis: Annotated[str, Field(min_length=1, max_length=16)]
    distance: Annotated[Finite, Field(ge=-500.0, le=500.0)]


class Move(_Motion):
    """To a pose: (theta, x, y, z, phi) for the 5-DOF robot (deg, mm, mm, mm, deg), the focus
    (x, y, z) mm for the xyz stage."""

    cmd: Literal["move"]
    pose: Annotated[list[Annotated[Finite, Field(ge=-1000.0, le=1000.0)]], Field(min_length=3, max_length=5)]


class Rotate(_Motion):
    """Turn the beam about the fixed focus by ``angle_deg``: about ``phi`` (J1) or ``theta``
    (5-DOF only)."""

    cmd: Literal["rotate"]
    angle_deg: Annotated[Finite, Field(ge=-360.0, le=360.0)]
    about: Literal["phi", "theta"] = "phi"


class Scan(_Motion):
    """A linear scan: the focus along the base axis x, y or z for ``length_mm`` at
    ``speed_mm_s``, recorded (frames and joints) into a session recording."""

    cmd: Literal["scan"]
    axis: Literal["x", "y", "z"]
    length_mm: Annotated[Finite, Field(ge=-500.0, le=500.0)]
    speed_mm_s: Speed


class Shutdown(_Req):
    """Stop the daemon (as a service stop: power off first)."""

    cmd: Literal["shutdown"]


Request = Annotated[
    Status
    | Watch
    | Unwatch
    | Template
    | Track
    | Follow
    | Arm
    | Fire
    | Stop
    | Acknowledge
    | Plan
    | PlanRecord
    | Record
    | Shutdown
    | Home
    | Jog
    | Move
    | Rotate
    | Scan,
    Field(discriminator="cmd"),
]
COMMANDS = (
    "status",
    "watch",
    "unwatch",
    "template",
    "track",
    "follow",
    "arm",
    "fire",
    "stop",
    "acknowledge",
    "plan",
    "plan_record",
    "record",
    "shutdown",
    "home",
    "jog",
    "move",
    "rotate",
    "scan",
)
MOTIONS = frozenset({"home", "jog", "move", "rotate", "scan"})
"""The robot's motions outside tracking: answered at once (started), then progress and done."""
OPERATOR_ONLY = frozenset(
    {"template", "track", "follow", "arm", "fire", "acknowledge", "plan", "record", "shutdown", *MOTIONS}
)
"""Commands that change what the robot or the HIFU does: only for the configured operators.
Anyone who may connect may ask for status, watch, and STOP."""

_adapter = TypeAdapter(Request)
_absolute = TypeAdapter(AbsolutePlan)  # a plan request with a "format" key


class RequestError(OperatorError):
    """A request that cannot be taken: ``code`` for scripts, ``message`` for people."""

    def __init__(self, code: str, message: str, id: object = None):
        super().__init__(message)
        self.code, self.message, self.id = code, message, id


def _safe_id(obj) -> object:
    v = obj.get("id") if isinstance(obj, dict) else None
    if (
        isinstance(v, bool)
        or not isinstance(v, (str, int))
        or (isinstance(v, str) and len(v) > 64)
        or (isinstance(v, int) and abs(v) > 2**53)
    ):
        return None
    return v


def _no_constants(name: str):
    raise ValueError(f"{name} is not JSON")  # Python's json takes NaN and Infinity; JSON does not


def parse_request(line: bytes, max_bytes: int = 16384):
    """One request line -> a validated request; a :class:`RequestError` that names what is wrong."""
    if len(line) > max_bytes:
        raise RequestError("too_large", f"request of {len(line)} bytes is over the limit of {max_bytes}")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError("not_utf8", f"request is not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    try:
        obj = json.loads(text, parse_constant=_no_constants)
    except (ValueError, RecursionError) as exc:
        raise RequestError("not_json", f"request is not JSON: {exc}"[:300]) from None
    if not isinstance(obj, dict):
        raise RequestError("not_object", f"a request is a JSON object, not {type(obj).__name__}")
    rid = _safe_id(obj)
    cmd = obj.get("cmd")
    if not isinstance(cmd, str):
        raise RequestError("invalid", 'a request needs "cmd", a string', rid)
    if cmd not in COMMANDS:
        raise RequestError("unknown_command", f"unknown command {cmd[:40]!r}; known: {', '.join(COMMANDS)}", rid)
    absolute = cmd == "plan" and "format" in obj
    try:
        return (_absolute if absolute else _adapter).validate_python(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"][0 if absolute else 1 :]) or "request"
        raise RequestError("invalid", f"{cmd}: {where}: {first['msg']}"[:300], rid) from None


def reply_ok(rid, result: dict | None = None) -> bytes:
    """The reply line for a request ``rid`` that succeeded, with its ``result``."""
    return _line({"id": rid, "ok": True, "result": result or {}})


def reply_error(rid, code: str, message: str) -> bytes:
    """The reply line for a request ``rid`` that was refused or failed: ``code`` for scripts,
    ``message`` for people."""
    return _line({"id": rid, "ok": False, "error": {"code": code, "message": message}})


def event(rid, kind: str, data: dict) -> bytes:
    """A line about request ``rid`` before (or instead of) its reply: ``kind`` is ``event``
    (a watch), ``progress`` or ``done`` (a long operation)."""
    return _line({"id": rid, kind: data})


def _line(obj: dict) -> bytes:
    return (json.dumps(obj, default=_default, allow_nan=False) + "\n").encode()


def _default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return [_finite(x) for x in o.tolist()]
    if isinstance(o, (np.floating, np.integer)):
        return _finite(o.item())
    if isinstance(o, (set, tuple)):
        return list(o)
    return str(o)


def _finite(x):
    return x if not isinstance(x, float) or math.isfinite(x) else None


def clean(obj):
    """NaN and inf -> None, recursively (JSON has neither)."""
    if isinstance(obj, float):
        return _finite(obj)
    if isinstance(obj, dict):
        return {k: clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    return obj
