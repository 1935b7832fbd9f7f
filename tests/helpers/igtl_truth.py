"""What a pyigtl client received during a treatment in the simulated room, against the room's
own ground truth (truth.jsonl: where the target really was, at what time).

The client's lines come from ``tests.helpers.igtl_client``. The daemon tracks the tissue under
its ROIs in the first frame it tracked, which was then at the focus; that tissue is the room's
stone shifted by a constant (the phantom moves rigidly), which the caller passes as ``shift``
(tracked tissue minus stone), defined from the room's truth as the end-to-end test defines it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IgtlErrors:
    """Per-snapshot distances from the room's truth, mm."""

    snapshots: int
    target: np.ndarray  # TargetToReference's origin to the tracked tissue
    placed: np.ndarray  # the tracked match pixel, placed by its IMAGE's matrix, to the tissue (in-plane)

    def summary(self) -> str:
        """One line for the test's output."""
        return (
            f"{self.snapshots} snapshots; TargetToReference vs truth: median {np.median(self.target):.3f} mm, "
            f"p90 {np.percentile(self.target, 90):.3f} mm ({len(self.target)}); image placement of the tracked "
            f"target: median {np.median(self.placed):.3f} mm, p90 {np.percentile(self.placed, 90):.3f} mm "
            f"({len(self.placed)})"
        )


def snapshots(lines: list[str]) -> list[dict]:
    """The client's messages grouped per published snapshot (each ends with its Status STRING)."""
    recs = [json.loads(x) for x in lines]
    assert recs and "first_image" in recs[0], recs[:1]
    out, cur = [], {}
    for rec in recs[1:]:
        cur[rec["device"]] = rec
        if rec["device"] == "Status":
            out.append(cur | {"status": json.loads(rec["string"])})
            cur = {}
    return out


def errors_against_truth(lines: list[str], truth: list[dict], shift) -> IgtlErrors:
    """TargetToReference and each IMAGE's placement of the tracked pixel against the tissue's
    true place at the snapshot's capture time."""
    truth = [x for x in truth if x.get("target") is not None]
    assert truth, "the room wrote no ground truth"
    tt = np.array([x["t"] for x in truth])
    tp = np.array([x["target"] for x in truth]) + np.asarray(shift, dtype=float)

    def tissue_at(t: float) -> np.ndarray:
        assert tt[0] <= t <= tt[-1], (t, tt[0], tt[-1])
        return np.array([np.interp(t, tt, tp[:, k]) for k in range(3)])

    snaps = snapshots(lines)
    target, placed = [], []
    for sn in snaps:
        tissue = tissue_at(sn["status"]["t_capture"])
        if "TargetToReference" in sn:
            target.append(np.linalg.norm(np.asarray(sn["TargetToReference"]["matrix"])[:3, 3] - tissue))
        for plane, match in sn["status"]["match_px"].items():
            if match is None or f"Image_{plane}" not in sn:
                continue
            m = np.asarray(sn[f"Image_{plane}"]["matrix"])
            dv = (m @ [match[0], match[1], 0.0, 1.0])[:3] - tissue
            n = m[:3, 2] / np.linalg.norm(m[:3, 2])
            placed.append(np.linalg.norm(dv - n * (dv @ n)))
    return IgtlErrors(len(snaps), np.asarray(target), np.asarray(placed))
