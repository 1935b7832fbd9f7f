"""Tang's workflow end to end on the command line: a simulated robot scan (PLUS sequence + device
set) -> niuts volume build -> niuts segment (4 anchors from the known shape) -> niuts plan make
-> niuts plan evaluate, checked against the lesion's ground truth."""

from __future__ import annotations

import json

import cv2
import numpy as np

from drivers.imaging.plus import write_sequence
from niuts_daemon.planning.phantom import device_set_xml, dice, linear_scan, voxel_centers
from niuts_daemon.planning.plan import read_plan
from niuts_daemon.volume.io import read_volume
from tests.unit.niuts_daemon.planning.conftest import LESION


def test_scan_volume_segment_plan_evaluate(tmp_path, niuts):
    def _niuts(*args) -> dict:
        r = niuts(*args)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    scan = linear_scan(LESION, (-14.0, 10.0), seed=5)
    fields = [
        {
            "ProbeToReferenceTransform": " ".join(f"{v:.9g}" for v in p.reshape(-1)),
            "ProbeToReferenceTransformStatus": "OK",
        }
        for p in scan.probe_to_base
    ]
    write_sequence(tmp_path / "scan.igs.mha", scan.frames, scan.timestamps, frame_fields=fields)
    (tmp_path / "scan.xml").write_text(device_set_xml(scan))

    info = _niuts(
        "volume", "build", "--sequence", str(tmp_path / "scan.igs.mha"), "--config", str(tmp_path / "scan.xml"),
        "--out", str(tmp_path / "scan.nrrd"),
    )  # fmt: skip
    assert info["frames_used"] == len(scan.frames)
    vol = read_volume(tmp_path / "scan.nrrd")
    truth = LESION.inside(voxel_centers(vol))

    anchors = {"slices": [{"anchors_mm": LESION.boundary_points(LESION.center[2], 4, 20.0).tolist()}]}
    (tmp_path / "anchors.json").write_text(json.dumps(anchors))
    _niuts(
        "segment", "--volume", str(tmp_path / "scan.nrrd"), "--anchors", str(tmp_path / "anchors.json"),
        "--out", str(tmp_path / "seg.json"), "--labels", str(tmp_path / "labels.nrrd"),
    )  # fmt: skip
    labels = read_volume(tmp_path / "labels.nrrd").data > 0
    assert dice(labels, truth) >= 0.9

    made = _niuts("plan", "make", "--segmentation", str(tmp_path / "seg.json"), "--out", str(tmp_path / "plan.toml"))
    assert made["spots"] >= 10
    ev = _niuts(
        "plan", "evaluate", "--segmentation", str(tmp_path / "seg.json"), "--plan", str(tmp_path / "plan.toml"),
        "--figure", str(tmp_path / "eval.png"),
    )  # fmt: skip
    assert ev["total"]["fnr_percent"] <= 5.0 and ev["total"]["centroid_deviation_mm_max"] <= 1.0

    # against the ground truth: the true lesion section on the plane, covered by the spots' circles
    plan = read_plan(tmp_path / "plan.toml")
    z = plan.planes_z_mm[0]
    res = 0.05
    xs, ys = np.meshgrid(np.arange(0, 40, res), np.arange(-20, 20, res))
    true_sec = LESION.inside(np.stack([xs, ys, np.full_like(xs, z)], axis=-1))
    treated = np.zeros(xs.shape, np.uint8)
    for s in plan.spots:
        c = (int(round(s.focus_mm[0] / res)), int(round((s.focus_mm[1] + 20) / res)))
        cv2.circle(treated, c, int(round(plan.params.ablation_diameter_mm / 2 / res)), 1, -1)
    treated = treated.astype(bool)
    fnr_truth = (true_sec & ~treated).sum() / true_sec.sum()
    assert fnr_truth <= 0.05
    cy, cx = np.nonzero(treated)
    ty, tx = np.nonzero(true_sec)
    assert np.hypot(cx.mean() - tx.mean(), cy.mean() - ty.mean()) * res <= 1.0
