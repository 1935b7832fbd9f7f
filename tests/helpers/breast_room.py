"""The simulated room with the breast phantom and the 5-DOF robot (issue 16): a configuration
for ``niuts sim room`` and the tests on it."""

from __future__ import annotations

import tomllib

from niuts_daemon.robot import five_dof
from tests.paths import REPO

ROOM_CONFIG = REPO / "examples" / "sim-room.toml"

#: the imaging plane's pixels and where the focus is in it: 200 x 240 px of 0.3 mm, the focus
#: at the middle column and 60 mm deep (the probe 60 mm below the focus, looking up the beam: the
#: elevation beam is narrowest there, 2.6 mm FWHM, against 3.3 mm at 40 mm deep, which blurs the scan's
#: volume along the scan: rendered offline, a 7 x 6 x 5 mm lesion's Dice was 0.86 at 40 mm, 0.88 at 60)
WIDTH_PX, HEIGHT_PX, PIXEL_MM, FOCUS_DEPTH_MM = 200, 240, 0.3, 60.0


def breast_room(**breast) -> dict:
    """The small machine's room (examples/sim-room.toml) with the 5-DOF robot, one imaging plane
    (Tang's probe in the transducer's centre: base x and the beam), the breast phantom
    (``[sim.breast]`` keys as given), no breathing, a tumour's error limit, and the monitoring's
    reference taken at each spot (the plan's spots are up to ~5 mm out of the plane)."""
    d = tomllib.loads(ROOM_CONFIG.read_text())
    robot = five_dof.robot()
    d["robot"] = robot.model_dump(exclude_none=True)
    d["motion"]["axes"] = [{"joint": j.name, "drive": {"backend": "sim"}} for j in robot.joints]
    d["imaging"]["probe_to_ee"] = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, -FOCUS_DEPTH_MM],
        [0.0, 0.0, 0.0, 1.0],
    ]
    half = WIDTH_PX * PIXEL_MM / 2
    fx, fy = WIDTH_PX // 2, round(FOCUS_DEPTH_MM / PIXEL_MM)
    plane = d["imaging"]["planes"][0]
    plane.update(
        width_px=WIDTH_PX,
        height_px=HEIGHT_PX,
        spacing_mm=[PIXEL_MM, PIXEL_MM],
        image_to_probe=[[1.0, 0.0, 0.0, -half], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        roi_px=[fx - 32, fy - 32, 64, 64],
    )
    d["imaging"]["planes"] = [plane]
    d["target"] |= {"kind": "tumour", "plan_reference": "spot"}
    d["sim"] |= {"phantom": "breast", "renderer": "scatterers", "breathing_pp_mm": [0.0, 0.0, 0.0], "drift_mm": 0.0}
    if breast:
        d["sim"]["breast"] = breast
    return d
