"""The daemon with a measured calibration chain: it runs on the file's transforms, records its hash (treatment
record and session recording), and
refuses to arm, naming the reason, once the file changed under it."""

from __future__ import annotations

import asyncio
import datetime as dt
import json

import numpy as np
import pytest

from niuts_daemon.calibration import chain
from niuts_daemon.config import load_config
from niuts_daemon.operations import Refused
from niuts_daemon.records import treatment
from niuts_daemon.records.session import read_session
from niuts_daemon.service import Service
from tests.helpers.run import run_service
from tests.paths import DEFAULT_CONFIG


def _chain_from_config(cfg, tmp_path):
    """A chain file holding exactly the configuration's own transforms (so the simulated room still matches)."""
    reports = {}
    for p in cfg.imaging.planes:
        m = np.array(p.image_to_probe, float)
        sx, sy = p.spacing_mm
        m[:3, :3] = m[:3, :3] * [sx, sy, (sx + sy) / 2]  # PLUS's form: the scale in the columns
        rep = {
            "image_to_probe": m.tolist(),
            "validation_3d_mm": {"mean": 0.9},
            "calibration_3d_mm": {"mean": 0.8},
            "image_size_px": [p.width_px, p.height_px],
            "date": "2026-01-01T00:00:00+00:00",
            "inputs": {"calibration": {"path": "cal.mha", "sha256": "c" * 64}},
        }
        reports[p.name] = tmp_path / f"probe-{p.name}.json"
        reports[p.name].write_text(json.dumps(rep))
    he = tmp_path / "he.json"
    he.write_text(
        json.dumps(
            {
                "marker_to_ee": cfg.imaging.probe_to_ee,
                "method": "test",
                "date": "2026-01-01T00:00:00+00:00",
                "residuals": {"tracker_mm": 0.1, "tracker_deg": 0.05},
                "inputs": {"poses": {"path": "poses.json", "sha256": "d" * 64}},
            }
        )
    )
    path = tmp_path / "chain.json"
    path.write_text(json.dumps(chain.build(reports, he, now=dt.datetime.now(dt.UTC))))
    return path


async def test_daemon_uses_records_and_guards_its_chain(tmp_path):
    base = load_config(DEFAULT_CONFIG)
    path = _chain_from_config(base, tmp_path)
    original = chain.file_sha256(path)
    cfg = base.model_copy(
        update={
            "calibration": base.calibration.model_copy(update={"file": str(path)}),
            "service": base.service.model_copy(update={"treatment_records": str(tmp_path / "records")}),
            "recording": base.recording.model_copy(update={"directory": str(tmp_path / "sessions")}),
        }
    )
    svc = Service(cfg)
    assert svc.chain_guard.refusals() == []
    for a, b in zip(svc.cfg.imaging.planes, base.imaging.planes, strict=True):
        assert np.array(a.image_to_probe) == pytest.approx(np.array(b.image_to_probe), abs=1e-12)
        assert a.spacing_mm == pytest.approx(b.spacing_mm)
    seen = {}

    async def during(s: Service):
        await s.set_recording(True)
        await asyncio.sleep(0.3)
        await s.set_recording(False)
        try:
            await s.ops.arm("tester")
        except Refused as exc:  # the room may refuse for its own reasons; never for the calibration
            assert not str(exc).startswith("calibration"), str(exc)
        s.ops.stop("tester")
        path.write_text(path.read_text() + " ")
        with pytest.raises(Refused) as exc:
            await s.ops.arm("tester")
        seen["why"] = str(exc.value)

    assert await run_service(svc, 1.5, during) == 0
    await asyncio.get_running_loop().shutdown_default_executor()  # set_recording's worker thread
    assert seen["why"].startswith("calibration: calibration file") and "changed since start-up" in seen["why"]
    (rec,) = list((tmp_path / "records").glob("treatment-*.jsonl"))
    cal = [line for line in treatment.read(rec) if line["event"] == "calibration"]
    assert cal and cal[0]["sha256"] == original and cal[0]["file"] == str(path)
    (session,) = list((tmp_path / "sessions").glob("session-*.h5"))
    events = [e for e in read_session(session)["events"] if e["event"] == "calibration"]
    assert events and events[0]["sha256"] == original


def test_required_without_a_file_refuses():
    base = load_config(DEFAULT_CONFIG)
    cfg = base.model_copy(update={"calibration": base.calibration.model_copy(update={"required": True})})
    _, guard = chain.guard_for(cfg)
    assert guard.refusals() == ["no calibration file configured (calibration.file) and calibration.required is set"]
    _, none = chain.guard_for(base)
    assert none is None  # the simulator's default: typed-in matrices, no calibration gate
