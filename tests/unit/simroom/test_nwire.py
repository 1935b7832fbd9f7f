"""The room's true calibration chain and its N-wire calibration session (``niuts sim nwire-scan``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from niuts_daemon.cli import main
from niuts_daemon.config import Config, load_config
from simroom import nwire, truth

ERROR = {  # as tests/integration/test_calibrated_treatment.py: 2.4 mm at the focus
    "probe_to_ee_mm": [0.0, 0.0, 1.5],
    "probe_to_ee_deg": [0.0, 0.0, 2.0],
    "image_to_probe_mm": [0.5, 0.5, 0.0],
    "image_to_probe_deg": [0.0, 0.0, 0.5],
}


def _cfg(error: dict | None = None) -> Config:
    d = load_config(None).model_dump()
    d["sim"]["chain_error"] = ERROR if error is None else error
    return Config.model_validate(d)


def test_the_offset_is_the_rotation_vector_and_translation_it_is_given():
    m = truth.offset([1.0, 2.0, 3.0], [0.0, 0.0, 90.0])
    np.testing.assert_allclose(m[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1.0, 2.0, 3.0])
    r = truth.offset([0, 0, 0], [3.0, -4.0, 0.0])[:3, :3]
    assert math.degrees(math.acos((np.trace(r) - 1) / 2)) == pytest.approx(5.0)
    np.testing.assert_allclose(r @ [3.0, -4.0, 0.0], [3.0, -4.0, 0.0], atol=1e-12)  # about its own axis


def test_the_rooms_true_chain_is_the_typed_in_one_times_the_configured_error():
    nominal, wrong = _cfg({}), _cfg()
    for i in range(2):
        np.testing.assert_allclose(truth.image_to_ee(nominal, i), truth.image_to_ee(load_config(None), i))
        want = (
            np.array(nominal.imaging.probe_to_ee)
            @ truth.offset(ERROR["probe_to_ee_mm"], ERROR["probe_to_ee_deg"])
            @ np.array(nominal.imaging.planes[i].image_to_probe)
            @ truth.offset(ERROR["image_to_probe_mm"], ERROR["image_to_probe_deg"])
        )
        np.testing.assert_allclose(truth.image_to_ee(wrong, i), want, atol=1e-12)
        focus_px = np.array([60.0, 60.0, 0.0, 1.0])  # pixel (200, 200) at 0.3 mm: the focus, typed in
        moved = np.linalg.norm((truth.image_to_ee(wrong, i) - truth.image_to_ee(nominal, i)) @ focus_px)
        assert 2.0 < moved < 5.0  # a few mm where the target is


def test_each_rendered_wire_echo_lies_on_its_wire_through_the_true_chain():
    cfg = _cfg()
    rng = np.random.default_rng(3)
    scan = nwire.NWireScan(cfg)
    for i, p in enumerate(cfg.imaging.planes):
        ph = nwire.phantom_to_base(cfg, i, rng)
        wires = nwire.WIRES @ ph[:3, :3].T + ph[:3, 3]
        q = np.asarray(cfg.robot.home) + [3.0, -5.0, 2.0]
        i2b = scan.robot.ee_pose(q) @ truth.image_to_ee(cfg, i)
        dots = nwire.crossings(i2b, tuple(p.spacing_mm), wires)
        base = (i2b @ np.column_stack([dots * p.spacing_mm, np.zeros(9), np.ones(9)]).T).T[:, :3]
        for (a, b), x in zip(wires, base, strict=True):
            u = (b - a) / np.linalg.norm(b - a)
            assert np.linalg.norm((x - a) - ((x - a) @ u) * u) < 1e-9
        img = nwire.render((p.width_px, p.height_px), tuple(p.spacing_mm), dots, (0.0, 0.0, 50.0), rng)
        for x, y in dots:  # an echo where each wire crosses, brighter than the water around it
            assert img[int(round(y)), int(round(x))] > 150 > np.median(img)


def test_the_session_calibrates_to_the_rooms_true_chain_through_the_command_line(tmp_path, capsys):
    cfg_path = tmp_path / "room.toml"
    d = load_config(None).model_dump(mode="json", exclude_none=True)
    d["sim"]["chain_error"] = ERROR
    import tomli_w

    cfg_path.write_text(tomli_w.dumps(d))
    out = tmp_path / "scan"
    assert main(["sim", "nwire-scan", "--config", str(cfg_path), "--out", str(out), "--frames", "20"]) == 0
    assert "niuts calibrate chain" in capsys.readouterr().out
    for p in ("center", "lateral"):
        args = ["--calibration", f"{out}/{p}-calibration.igs.mha", "--validation", f"{out}/{p}-validation.igs.mha"]
        args += ["--phantom", f"{out}/phantom-{p}.xml", "--json", f"{out}/probe-{p}.json"]
        assert main(["calibrate", "probe", *args]) == 0
    assert main(["calibrate", "hand-eye", "--poses", f"{out}/hand-eye.json", "--json", f"{out}/he.json"]) == 0
    chain_args = ["--probe", f"center={out}/probe-center.json", "--probe", f"lateral={out}/probe-lateral.json"]
    assert main(["calibrate", "chain", *chain_args, "--hand-eye", f"{out}/he.json", "--out", f"{out}/c.json"]) == 0
    chain = json.loads((out / "c.json").read_text())
    true = json.loads((out / "truth.json").read_text())
    p2e = np.array(chain["probe_to_ee"]["matrix"])
    for p in ("center", "lateral"):
        sp = chain["planes"][p]["spacing_mm"]
        mapped = p2e @ np.array(chain["planes"][p]["image_to_probe"]["matrix"]) @ [200 * sp[0], 200 * sp[1], 0, 1]
        real = np.array(true["probe_to_ee"]) @ np.array(true["planes"][p]["image_to_probe"]) @ [60.0, 60.0, 0, 1]
        typed = np.array(true["typed_in_probe_to_ee"]) @ np.array(true["planes"][p]["typed_in_image_to_probe"])
        assert np.linalg.norm(mapped - real) < 0.3, p  # the focus pixel, calibrated
        assert np.linalg.norm(typed @ [60.0, 60.0, 0, 1] - real) > 2.0, p  # and typed in


def test_a_bad_scan_request_is_refused_by_name(tmp_path, capsys):
    assert main(["sim", "nwire-scan", "--out", str(tmp_path / "s"), "--frames", "2"]) == 2
    assert "--frames 2" in capsys.readouterr().err


def test_a_five_dof_room_calibrates_too_and_its_rotations_let_ax_xb_find_the_probe(tmp_path):
    from niuts_daemon.calibration import handeye
    from niuts_daemon.calibration.fcal import calibrate_probe
    from niuts_daemon.robot import five_dof

    d = load_config(None).model_dump()
    d["robot"] = five_dof.robot().model_dump()
    d["motion"]["axes"] = [dict(d["motion"]["axes"][0], joint=j["name"]) for j in d["robot"]["joints"]]
    d["sim"]["chain_error"] = ERROR
    cfg = Config.model_validate(d)
    scan = nwire.NWireScan(cfg, nwire.ScanSettings(frames=15, validation_frames=8))
    paths = scan.write(tmp_path)
    res = calibrate_probe(paths["center.calibration"], paths["center.validation"], paths["center.phantom"])
    poses = json.loads((tmp_path / "hand-eye.json").read_text())
    true_px = truth.true_image_to_probe(cfg, 0) @ np.diag([0.3, 0.3, 1.0, 1.0])
    roi = np.array([199.5, 199.5, 0.0, 1.0])
    assert np.linalg.norm((res.image_to_probe - true_px) @ roi) < 0.3
    b_e, t_p = np.array(poses["ee_to_base"]), np.array(poses["marker_to_tracker"])
    rot, tr = handeye.pose_error(handeye.solve(b_e, t_p, "daniilidis").marker_to_ee, truth.true_probe_to_ee(cfg))
    assert rot < 0.3 and tr < 0.5  # no registration needed: the mechanism turns the probe
