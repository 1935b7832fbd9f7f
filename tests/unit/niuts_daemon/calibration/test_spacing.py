from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from niuts_daemon.calibration import spacing
from niuts_daemon.calibration.phantom import CalibrationError
from niuts_daemon.cli import main


def test_one_distance_gives_an_isotropic_spacing():
    s = spacing.from_distances([(100.0, 50.0, 400.0, 450.0, 40.0)])
    assert not s.per_axis and s.x_mm == s.y_mm == pytest.approx(40.0 / 500.0)


def test_two_directions_give_a_scale_per_axis():
    sx, sy = 0.078, 0.0736
    pairs = [
        (10, 10, 10 + 25 / sx, 10, 25.0),
        (10, 10, 10, 10 + 10 / sy, 10.0),
        (5, 5, 5 + 15 / sx, 5 + 8 / sy, float(np.hypot(15, 8))),
    ]
    s = spacing.from_distances(pairs)
    assert s.per_axis and (s.x_mm, s.y_mm) == pytest.approx((sx, sy), rel=1e-9)
    assert max(abs(r) for r in s.residuals_mm) < 1e-9


def test_bad_measurements_are_named():
    with pytest.raises(CalibrationError, match="no measurement"):
        spacing.from_distances([])
    with pytest.raises(CalibrationError, match="measurement 2: its two points are less than 1 px apart"):
        spacing.from_distances([(0, 0, 10, 0, 1.0), (5, 5, 5.2, 5, 1.0)])
    with pytest.raises(CalibrationError, match="must be positive"):
        spacing.from_distances([(0, 0, 10, 0, -1.0)])


def test_refined_points_on_an_image(tmp_path, capsys):
    img = np.zeros((200, 300), np.uint8)
    cv2.circle(img, (50, 100), 4, 255, -1)
    cv2.circle(img, (250, 100), 4, 255, -1)
    path = tmp_path / "dots.png"
    cv2.imwrite(str(path), img)
    out = tmp_path / "sp.json"
    # clicks 3 px off; the refinement finds the echoes' centres, 200 px apart = 20 mm
    assert main(["calibrate", "spacing", "--pair", "53,98,247,103,20", "--image", str(path), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["spacing_mm"] == pytest.approx([0.1, 0.1], rel=1e-3)
    assert main(["calibrate", "spacing", "--pair", "53,98,247,103,20", "--image", str(tmp_path / "none.png")]) == 1
    assert "cannot read" in capsys.readouterr().err
