from __future__ import annotations

import numpy as np
import pytest

from niuts_daemon.calibration.phantom import CalibrationError, Wire, make_nwire, read_phantom

from .conftest import DEVICESET, needs_plus


@needs_plus
def test_reads_the_fcal_phantom(phantom):
    assert len(phantom.nwires) == 3
    assert [w.name for w in phantom.nwires[0].wires] == ["1:E2_e2", "2:I2_f2", "3:J2_j2"]
    assert [nw.side_distance_mm for nw in phantom.nwires] == pytest.approx([25.0, 30.0, 30.0])
    assert phantom.pattern_spacing_mm() == pytest.approx([5.0, 5.0])
    assert phantom.phantom_to_reference[0, 3] == pytest.approx(9.59137)
    assert phantom.segmentation.approximate_spacing_mm == pytest.approx(0.078)
    assert phantom.segmentation.clip_origin == (27, 27)
    # the diagonal I2 (40,0)-f2 (25,40) meets the line of E2 (x = 20) at y = 53.3 and J2 (x = 45) at y = -13.3
    assert phantom.nwires[0].w12 == pytest.approx([20.0, 160 / 3, 10.0])
    assert phantom.nwires[0].w32 == pytest.approx([45.0, -40 / 3, 10.0])
    assert phantom.nwires[0].alpha_range() == pytest.approx((0.2, 0.8))


def _cut(nw, origin, normal):
    """Where a plane (origin, normal) crosses each of the N's three wires."""
    out = []
    for w in nw.wires:
        d = w.back - w.front
        t = ((origin - w.front) @ normal) / (d @ normal)
        out.append(w.front + t * d)
    return out


@needs_plus
def test_middle_point_from_the_ratio_is_where_the_plane_cuts_the_diagonal(phantom):
    rng = np.random.default_rng(0)
    for _ in range(50):
        nw = phantom.nwires[rng.integers(3)]
        normal = np.array([0.0, 1.0, 0.0]) + rng.normal(0, 0.3, 3)
        normal /= np.linalg.norm(normal)
        p1, p2, p3 = _cut(nw, np.array([30.0, rng.uniform(5, 35), 5.0]), normal)
        alpha = np.linalg.norm(p2 - p1) / np.linalg.norm(p3 - p1)
        assert nw.middle_point(alpha) == pytest.approx(p2, abs=1e-9)


def test_parallel_sides_are_required():
    w = [Wire("a", np.zeros(3), np.array([0.0, 40, 0])), Wire("b", np.array([5.0, 0, 0]), np.array([10.0, 40, 0]))]
    with pytest.raises(CalibrationError, match="not parallel"):
        make_nwire((w[0], w[1], Wire("c", np.array([20.0, 0, 0]), np.array([30.0, 40, 0]))))


def test_bad_files_are_named(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        read_phantom(tmp_path / "missing.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<PlusConfiguration><PhantomDefinition/></PlusConfiguration>")
    with pytest.raises(CalibrationError, match="no PhantomDefinition/Geometry"):
        read_phantom(bad)
    if DEVICESET.exists():
        text = DEVICESET.read_text().replace('From="Phantom" To="Reference"', 'From="Phantom" To="Elsewhere"')
        (tmp_path / "noreg.xml").write_text(text)
        with pytest.raises(CalibrationError, match="From=Phantom To=Reference"):
            read_phantom(tmp_path / "noreg.xml")
        text = DEVICESET.read_text().replace('EndPointFront="20.0 0.0 10.0"', 'EndPointFront="20.0 0.0"')
        (tmp_path / "short.xml").write_text(text)
        with pytest.raises(CalibrationError, match="1:E2_e2 EndPointFront: expected 3 numbers"):
            read_phantom(tmp_path / "short.xml")
