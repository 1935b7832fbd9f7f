"""The OpenIGTLink messages of one live snapshot (pyigtl's codec), as 3D Slicer's OpenIGTLinkIF
takes them: per plane an IMAGE whose matrix is its ImageToReference (pixel indices to the robot
base, mm, through the calibration chain and the pose at the frame's capture), so Slicer places
the slice in 3-D; TRANSFORMs ProbeToReference, TargetToReference, FocusToReference and one per
plan spot (SpotNToReference); STRINGs Mode, Power, ServoErrorMm and Correlation_PLANE."""

from __future__ import annotations

import json

import numpy as np
import pyigtl


def image_device(plane: str) -> str:
    """The IMAGE message's device name of one plane (Slicer names its volume node after it)."""
    return f"Image_{plane}"


def _fmt(x, nd: int = 3) -> str:
    return "unknown" if x is None else f"{x:.{nd}f}"


def power_text(p: dict) -> str:
    """The power as the output read it back: ``off``, ``ON 0.50`` or ``unknown``."""
    if not p or p.get("state") == "unknown":
        return "unknown"
    return f"ON {p['level']:.2f}" if p.get("state") == "on" else "off"


def messages_of(meta: dict, images: list[np.ndarray | None]) -> list[pyigtl.MessageBase]:
    """Every message of one snapshot, images first. Transforms that are unknown this cycle (no
    target while not tracking) are left out: Slicer keeps the last one it had."""
    ts = None  # pyigtl stamps them with the wall clock now
    out: list[pyigtl.MessageBase] = []
    for p, img in zip(meta["planes"], images, strict=False):
        if img is None:
            continue
        m = np.asarray(p["image_to_reference"], dtype=float)
        out.append(
            pyigtl.ImageMessage(
                img[np.newaxis, :, :],
                ijk_to_world_matrix=m,
                world_coordinate_system="ras",  # the reference frame as it is: Slicer's RAS, no LPS flip
                timestamp=ts,
                device_name=image_device(p["name"]),
            )
        )
    for name, m in meta["transforms"].items():
        if m is not None:
            out.append(pyigtl.TransformMessage(np.asarray(m, dtype=float), timestamp=ts, device_name=name))
    strings = {
        "Mode": meta["mode"],
        "Power": power_text(meta.get("power", {})),
        "ServoErrorMm": _fmt(meta.get("servo_error_mm")),
        "Faults": ",".join(sorted(meta.get("faults", {}))) or "none",
    }
    for p in meta["planes"]:
        strings[f"Correlation_{p['name']}"] = _fmt(p.get("correlation"))
    strings["Status"] = json.dumps(
        {k: meta.get(k) for k in ("seq", "t_capture", "mode", "servo_error_mm", "limit_mm", "verdict", "truth_mm")}
        | {"correlation": {p["name"]: p.get("correlation") for p in meta["planes"]}}
        | {"match_px": {p["name"]: p.get("match_px") for p in meta["planes"]}}
    )
    for name, text in strings.items():  # Status last: a client knows the snapshot is complete
        out.append(pyigtl.StringMessage(str(text), timestamp=ts, device_name=name))
    return out


def pack(messages: list[pyigtl.MessageBase]) -> bytes:
    """The messages as one buffer, ready for a socket."""
    return b"".join(m.pack() for m in messages)
