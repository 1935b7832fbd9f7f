"""PLUS's fCal reproduced on its own recordings through `niuts calibrate probe` (the issue's acceptance figures)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from niuts_daemon.cli import main
from tests.unit.niuts_daemon.calibration.conftest import CAL, DEVICESET, RESULTS, VAL, needs_plus
from tests.unit.niuts_daemon.calibration.test_probe import _angle_deg


@needs_plus
@pytest.mark.skipif(not RESULTS.exists(), reason="PLUS results not present")
def test_cli_reproduces_plus_fcal(tmp_path, capsys):
    from niuts_daemon.calibration.plus_results import read_plus_results

    out = tmp_path / "probe.json"
    rc = main(
        [
            "calibrate",
            "probe",
            "--calibration",
            str(CAL),
            "--validation",
            str(VAL),
            "--phantom",
            str(DEVICESET),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    assert "ImageToProbe" in capsys.readouterr().out
    rep = json.loads(out.read_text())
    ref = read_plus_results(RESULTS)
    m = np.array(rep["image_to_probe"])
    assert m.shape == (4, 4)
    assert np.linalg.norm(m[:3, 3] - ref.image_to_probe[:3, 3]) < 0.5
    assert _angle_deg(m, ref.image_to_probe) < 0.5
    assert rep["validation_3d_mm"]["mean"] == pytest.approx(ref.validation_3d_mm[0], rel=0.05)
    assert rep["validation_3d_mm"]["std"] == pytest.approx(ref.validation_3d_mm[1], rel=0.05)
    assert rep["calibration_3d_mm"]["mean"] == pytest.approx(ref.calibration_3d_mm[0], rel=0.05)
    assert rep["frames_used"] == 188 and rep["validation_frames_used"] == 94
    assert rep["labelling"] == {**rep["labelling"], "first_nwire_on_top": True, "wire1_on_right": True}
    assert rep["inputs"]["calibration"]["sha256"] and rep["validation_2d_px"]["1:E2_e2"]["mean"][0] == pytest.approx(
        -6.4795, abs=0.3
    )
