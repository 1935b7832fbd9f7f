"""The room's breast phantom: configured, validated, rendered for the robot's pose, and its truth."""

from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.errors import ConfigError
from niuts_daemon.robot import kinematics
from simroom.room import Room
from tests.helpers.breast_room import FOCUS_DEPTH_MM, PIXEL_MM, WIDTH_PX, breast_room


def test_the_kidney_stays_the_default_and_bad_breast_values_are_refused_by_name():
    assert parse_config(breast_room()).sim.phantom == "breast"
    d = breast_room()
    d["sim"]["phantom"] = "lung"
    with pytest.raises(ConfigError, match=r"sim\.phantom"):
        parse_config(d)
    with pytest.raises(ConfigError, match=r"sim\.breast\.lesion_semi_axes_mm"):
        parse_config(breast_room(lesion_semi_axes_mm=[6.0, 0.5, 4.0]))
    with pytest.raises(ConfigError, match=r"sim\.breast\.bogus"):
        parse_config(breast_room(bogus=1))
    with pytest.raises(ConfigError, match=r"lesion_center_mm: the lesion .* must lie above the skin"):
        parse_config(breast_room(lesion_center_mm=[20.0, 0.0, 272.0]))
    d = breast_room()
    d["sim"]["renderer"] = "speckle-field"
    with pytest.raises(ConfigError, match=r"renderer: the breast phantom is rendered by 'scatterers'"):
        parse_config(d)
    d["sim"] |= {"phantom": "kidney"}
    del d["sim"]["phantom"]
    assert parse_config(d).sim.phantom == "kidney"


def test_the_lesion_is_rendered_hypoechoic_where_it_is_for_the_robots_pose():
    cfg = parse_config(breast_room(lesion_center_mm=[18.0, 1.0, 300.0], lesion_semi_axes_mm=[6.0, 4.0, 4.0]))
    room = Room(cfg)
    kin = kinematics.build(cfg.robot)
    c = np.asarray(cfg.sim.breast.lesion_center_mm)
    mid = (round(FOCUS_DEPTH_MM / PIXEL_MM), WIDTH_PX // 2)  # the focus's pixel (row, column)

    def frame(focus):
        room.actual = kin.inverse((90.0, *focus, 0.0))
        return room.render(0.0)[1][0].astype(float)

    f = frame(c)
    inside = f[mid[0] - 8 : mid[0] + 8, mid[1] - 12 : mid[1] + 12].mean()
    around = f[mid[0] - 8 : mid[0] + 8, mid[1] + 30 : mid[1] + 54].mean()  # 9-16 mm to the side: tissue
    assert inside < around - 40
    # 10 mm along x: the lesion is 10 mm to the left in the image (33 px), and gone along y
    f = frame(c + [10.0, 0.0, 0.0])
    assert f[mid[0] - 8 : mid[0] + 8, mid[1] - 45 : mid[1] - 21].mean() < around - 40
    f = frame(c + [0.0, 8.0, 0.0])
    assert f[mid[0] - 8 : mid[0] + 8, mid[1] - 12 : mid[1] + 12].mean() > around - 15
    # the image's first 10 mm (z 260-270) are the water below the skin: dark
    f = frame(c)
    assert f[: round(8.0 / PIXEL_MM)].mean() < 40


def test_the_truth_gives_the_lesion_and_its_drift():
    cfg = parse_config(breast_room(drift_mm=[0.0, 2.0, 0.0], drift_s=10.0))
    room = Room(cfg, world=False)
    assert room.lesion_at(0.0) == {"center_mm": [20.0, 0.0, 300.0], "semi_axes_mm": [6.0, 4.5, 4.5], "yaw_deg": 0.0}
    assert room.lesion_at(5.0)["center_mm"] == [20.0, 1.0, 300.0]
    assert room.lesion_at(60.0)["center_mm"] == [20.0, 2.0, 300.0]
    assert Room(parse_config(breast_room()), world=False).lesion_at(30.0)["center_mm"] == [20.0, 0.0, 300.0]
