"""The robust build on a real recording it was not tuned on: PLUS's stepper-driven wire phantom.

The issue's third case: every ROI was refused ("straddles tissues", "under 3 breathing
periods"), with ``--method plain`` too. A stepper recording has no breathing: the build must
say so and build anyway, and the tracker must follow the echo against the encoder."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from drivers.imaging.plus import read_sequence
from niuts_daemon.tracking import template as tm
from niuts_daemon.tracking.offline import tracker_for
from tests.paths import REPO

USTC = REPO.parent / "shared" / "data" / "plus" / "TestImages" / "USTC_FrameGrabber_TemplateTranslationData.igs.mha"
pytestmark = pytest.mark.skipif(not USTC.exists(), reason="shared PLUS data not present")
SPACING = (0.266593, 0.263840)  # USTC_FrameGrabber_StepperCalibrationResultBaseline.xml


def test_a_wire_echo_builds_without_breathing_and_follows_the_encoder():
    seq = read_sequence(USTC)
    frames, ts, enc = list(seq.frames), seq.timestamps - seq.timestamps[0], seq.values("TemplatePosition")
    roi = (346, 168, 32, 32)  # the parallel wire's echo near (361, 183)
    t = tm.build(frames, ts, roi)
    d = t.diagnostics
    assert not d["period"]["found"] and d["checks_skipped"] and d["bank_entries"] >= 1
    assert d["kept_fraction"] >= 0.1 and all(r["offset_px"] <= 0.5 for r in d["reference"] if r["kept"])
    tr = tracker_for(t)
    tr.start_at(*roi[:2], 0.0)
    xy = np.array([roi[:2]] + [tr.step(f, tt).pos for f, tt in zip(frames[1:], ts[1:], strict=True)], dtype=float)
    assert np.all(np.isfinite(xy))  # trusted in every frame
    mm = (xy - xy[0]) * SPACING
    a = np.column_stack([enc - enc[0], np.ones_like(enc)])
    coef, *_ = np.linalg.lstsq(a, mm, rcond=None)
    # PLUS's own calibration: the stepper axis tilts 0.0374 mm per mm in image y
    assert coef[0, 1] == pytest.approx(0.0374, abs=0.004)
    assert np.hypot(*(mm - a @ coef).T).max() < 0.25


def test_plain_and_robust_cli_build_every_wire_roi(tmp_path):
    cmd = [sys.executable, "-m", "niuts_daemon.cli", "template", "build", "--video", str(USTC)]
    for method, roi in (("plain", "283,245,32,32"), ("robust", "283,245,32,32")):  # the N-wire's diagonal
        out = tmp_path / f"{method}.npz"
        r = subprocess.run(
            cmd + ["--roi", roi, "--method", method, "--out", str(out), "--json", "-"],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=REPO,
        )
        assert r.returncode == 0, r.stderr
        assert tm.load(out).method == method
        assert f'"method": "{method}"' in r.stdout
