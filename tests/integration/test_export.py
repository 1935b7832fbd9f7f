"""``niuts export SESSION.h5 --plus OUT.igs.nrrd``: a real session recording as PLUS sequences,
read back with the project's PLUS reader: the same frames, their times, and per frame the
ImageToReference of the calibration chain at the recorded pose."""

from __future__ import annotations

import asyncio
import json
import tomllib

import h5py
import numpy as np
import pytest

from drivers.imaging.plus import read_sequence
from niuts_daemon import cli
from niuts_daemon.config import parse_config
from niuts_daemon.robot.chain import image_to_ee
from niuts_daemon.service import Service
from tests.helpers.run import run_service
from tests.paths import DEFAULT_CONFIG


@pytest.fixture
async def session(tmp_path):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["recording"]["directory"] = str(tmp_path)
    svc = Service(parse_config(d))
    got = {}

    async def during(s: Service) -> None:
        await s.set_recording(True)
        await asyncio.sleep(2.0)
        got["file"] = (await s.set_recording(False))["recording"]["file"]

    assert await run_service(svc, 3.5, during) == 0
    await asyncio.get_running_loop().shutdown_default_executor()
    return got["file"], svc.cfg


async def test_export_writes_one_plus_sequence_per_plane_that_the_plus_reader_reads_back(session, tmp_path, capsys):
    path, cfg = session
    out = tmp_path / "sess.igs.nrrd"
    assert cli.main(["export", str(path), "--plus", str(out)]) == 0
    files = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["files"]
    assert [f["file"] for f in files] == [str(out), str(tmp_path / "sess_lateral.igs.nrrd")]
    with h5py.File(path, "r") as f:
        c = f["cycles"]
        row_of = {int(q): i for i, q in enumerate(c["seq"][()])}
        for k, (plane, meta) in enumerate(zip(["center", "lateral"], files, strict=True)):
            seq = read_sequence(meta["file"])
            recorded = f["frames"][plane][()]
            seqs = f["frames"][f"{plane}_seq"][()]
            assert len(seq) == meta["frames"] == len(recorded) > 5
            assert np.array_equal(seq.frames, recorded)  # lossless, MF
            assert seq.spacing == pytest.approx(tuple(cfg.imaging.planes[k].spacing_mm))
            assert seq.timestamps[0] == 0.0 and np.all(np.diff(seq.timestamps) > 0)
            mats, ok = seq.transform("ImageToReferenceTransform")
            assert ok.all()
            sx, sy = cfg.imaging.planes[k].spacing_mm
            for i in (0, len(seq) // 2, len(seq) - 1):
                r = row_of[int(seqs[i])]
                pose = np.array([[c[f"pose_{a}{b}"][r] for b in range(4)] for a in range(4)])
                want = pose @ image_to_ee(cfg, k) @ np.diag([sx, sy, 1.0, 1.0])
                assert np.allclose(mats[i], want, atol=1e-4)
                assert seq.values("FrameNumber")[i] == seqs[i]
            tmats, tok = seq.transform("TargetToReferenceTransform")
            assert tok.any()  # the simulator's target is tracked
            r = row_of[int(seqs[np.argmax(tok)])]
            assert np.allclose(tmats[np.argmax(tok), :3, 3], [c[f"target_{a}"][r] for a in "xyz"], atol=1e-4)


def test_export_of_a_file_that_is_no_session_names_it(tmp_path, capsys):
    bad = tmp_path / "x.h5"
    bad.write_bytes(b"not hdf5")
    assert cli.main(["export", str(bad), "--plus", str(tmp_path / "o.igs.nrrd")]) == 1
    assert str(bad) in capsys.readouterr().err
