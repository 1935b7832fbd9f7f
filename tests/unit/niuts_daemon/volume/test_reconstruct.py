"""Volume reconstruction: PLUS's reference volumes, the compounding modes, clipping, files, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.imaging.plus import read_sequence
from niuts_daemon.errors import ConfigError, FrameError
from niuts_daemon.volume.io import Volume, read_volume, write_volume
from niuts_daemon.volume.paste import pixel_mask
from niuts_daemon.volume.plusconfig import ReconParams, read_device_set, split_transform_name
from niuts_daemon.volume.reconstruct import TrackedFrame, fill_holes, frames_from_sequence, reconstruct
from tests.paths import REPO

PLUS = REPO.parent / "shared" / "data" / "plus"
SPINE = PLUS / "TestImages" / "SpinePhantomFreehand.igs.mha"
CASES = {
    "NNLATE": PLUS / "ConfigFiles/Testing/PlusDeviceSet_VolumeReconstructionOnly_SonixRP_TRUS_D70mm_NN_LATE.xml",
    "LNMAXI": PLUS / "ConfigFiles/Testing/PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_LN_MAXI.xml",
}
needs_plus = pytest.mark.skipif(not SPINE.exists(), reason="shared PLUS data not present")


@pytest.fixture(scope="module")
def spine_frames():
    return frames_from_sequence(read_sequence(SPINE))


@needs_plus
@pytest.mark.parametrize("case", sorted(CASES))
def test_reproduces_plus_reference_volume(case, spine_frames):
    ds = read_device_set(CASES[case])
    res = reconstruct(spine_frames, ds.params, ds.transforms)
    ref = read_volume(PLUS / "TestImages" / f"vtkVolumeReconstructorTest{case}volumeRef.mha")
    g = res.grid
    assert res.frames_used == 21
    assert g.data.shape == ref.data.shape
    assert np.allclose(g.origin, ref.origin, atol=1e-3)  # the reference header rounds to 6 digits
    assert np.allclose(g.spacing, ref.spacing)
    identical = np.mean(g.data == ref.data)
    scanned = (g.data > 0) | (ref.data > 0)
    assert identical >= 0.99
    assert np.mean(g.data[scanned] == ref.data[scanned]) >= 0.99  # not just the empty background


@needs_plus
def test_device_set_is_read_as_plus_reads_it():
    p = read_device_set(CASES["NNLATE"]).params
    assert p.spacing == (0.5, 0.5, 0.5)
    assert p.clip_origin == (192, 16) and p.clip_size == (420, 580)
    assert p.fan_angles_deg == (-45.0, 45.0) and p.fan_origin_px == (380.0, 20.0)
    assert (p.fan_radius_start_px, p.fan_radius_stop_px) == (120.0, 360.0)
    assert (p.interpolation, p.compounding, p.fill_holes) == ("NEAREST_NEIGHBOR", "LATEST", False)


def _params(**kw) -> ReconParams:
    return ReconParams(spacing=(1.0, 1.0, 1.0), **kw)


def _frame(value: int, z: float, h: int = 4, w: int = 6) -> TrackedFrame:
    """A constant frame in the plane z of the reference frame, pixel (u, v) at (u, v, z) mm."""
    m = np.eye(4)
    m[2, 3] = z
    return TrackedFrame(np.full((h, w), value, dtype=np.uint8), {("Image", "Reference"): m})


def test_extent_is_fitted_to_the_frames():
    res = reconstruct([_frame(10, 0.0), _frame(20, 3.0)], _params(compounding="LATEST"), {})
    g = res.grid
    assert g.shape_xyz == (6, 4, 4)
    assert np.allclose(g.origin, [0, 0, 0])
    assert np.all(g.data[0] == 10) and np.all(g.data[3] == 20) and np.all(g.data[1:3] == 0)


@pytest.mark.parametrize(
    ("mode", "expected"), [("LATEST", 200), ("MAXIMUM", 200), ("MEAN", 150)], ids=["latest", "max", "mean"]
)
@pytest.mark.parametrize("interp", ["NEAREST_NEIGHBOR", "LINEAR"])
def test_compounding_two_frames_on_the_same_voxels(mode, expected, interp):
    frames = [_frame(100, 0.0), _frame(200, 0.0), _frame(0, 2.0)]
    g = reconstruct(frames, _params(compounding=mode, interpolation=interp), {}).grid
    inner = g.data[0, :3, :5]  # linear needs all eight corners inside, so the far edge stays empty
    assert np.all(inner == expected)


def test_latest_keeps_the_last_frame_even_when_darker():
    frames = [_frame(200, 0.0), _frame(50, 0.0), _frame(0, 1.0)]
    g = reconstruct(frames, _params(compounding="LATEST"), {}).grid
    assert np.all(g.data[0] == 50)


def test_clip_rectangle_and_fan_keep_only_their_pixels():
    rect = pixel_mask(_params(clip_origin=(2, 1), clip_size=(3, 2)), 6, 8)
    assert rect.sum() == 4 * 3  # both ends inclusive, as PLUS's GetClipExtent
    assert rect[1, 2] and rect[3, 5] and not rect[0, 2] and not rect[1, 6]
    fan = pixel_mask(
        _params(fan_angles_deg=(-30.0, 30.0), fan_origin_px=(50.0, 0.0), fan_radius_start_px=10, fan_radius_stop_px=40),
        60,
        101,
    )
    assert fan[20, 50]  # on the axis, between the radii
    assert not fan[5, 50]  # inside the start radius
    assert not fan[45, 50]  # beyond the stop radius
    assert not fan[20, 50 + 15]  # outside the 30 deg line (tan 30 * 20 = 11.5 px)
    assert fan[20, 50 + 9]


def test_fill_holes_fills_a_gap_between_slices_only():
    res = reconstruct([_frame(100, 0.0), _frame(100, 2.0)], _params(compounding="MEAN"), {})
    g = res.grid
    assert np.all(g.data[1] == 0)
    n = fill_holes(g)
    assert n == g.data[1].size and np.all(g.data[1] == 100)


def test_broken_transform_chain_is_a_clear_error():
    f = TrackedFrame(np.zeros((4, 4), np.uint8), {("Probe", "Tracker"): np.eye(4)})
    with pytest.raises(FrameError, match="ImageToReference"):
        reconstruct([f], _params(), {})


def test_device_set_errors_name_the_attribute(tmp_path: Path):
    p = tmp_path / "ds.xml"
    p.write_text('<PlusConfiguration><VolumeReconstruction Interpolation="LINEAR"/></PlusConfiguration>')
    with pytest.raises(ConfigError, match="OutputSpacing"):
        read_device_set(p)
    p.write_text('<PlusConfiguration><VolumeReconstruction OutputSpacing="1 1" /></PlusConfiguration>')
    with pytest.raises(ConfigError, match="OutputSpacing.*3"):
        read_device_set(p)
    p.write_text(
        '<PlusConfiguration><VolumeReconstruction OutputSpacing="1 1 1" CompoundingMode="AVG"/></PlusConfiguration>'
    )
    with pytest.raises(ConfigError, match="CompoundingMode 'AVG'"):
        read_device_set(p)


def test_transform_names_split_at_the_capitalised_to():
    assert split_transform_name("ProbeToTracker") == ("Probe", "Tracker")
    assert split_transform_name("StylusTipToStylus") == ("StylusTip", "Stylus")
    assert split_transform_name("Tomato") is None


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_volume_files_keep_their_geometry(tmp_path: Path, suffix: str):
    rng = np.random.default_rng(1)
    vol = Volume(rng.integers(0, 255, (3, 4, 5), dtype=np.uint8), np.array([-1.5, 2.0, 30.25]), np.array([0.5, 0.4, 2]))
    write_volume(tmp_path / f"v{suffix}", vol)
    back = read_volume(tmp_path / f"v{suffix}")
    assert np.array_equal(back.data, vol.data)
    assert np.allclose(back.origin, vol.origin) and np.allclose(back.spacing, vol.spacing)
    assert np.allclose(back.index_to_world() @ [4, 3, 2, 1], vol.index_to_world() @ [4, 3, 2, 1])
    with pytest.raises(ValueError, match=r"\.mha or \.nrrd"):
        write_volume(tmp_path / "v.png", vol)


@needs_plus
def test_cli_volume_build_writes_nrrd_that_matches_the_reference(tmp_path: Path):
    out = tmp_path / "vol.nrrd"
    cmd = [sys.executable, "-m", "niuts_daemon.cli", "volume", "build", "--sequence", str(SPINE)]
    r = subprocess.run(
        [*cmd, "--config", str(CASES["NNLATE"]), "--out", str(out)], capture_output=True, text=True, cwd=REPO
    )
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["size"] == [80, 93, 98] and info["frames_used"] == 21
    ref = PLUS / "TestImages" / "vtkVolumeReconstructorTestNNLATEvolumeRef.mha"
    cmp = subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "volume", "compare", str(out), str(ref)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert cmp.returncode == 0, cmp.stdout + cmp.stderr
    assert json.loads(cmp.stdout)["identical_fraction"] >= 0.99
    bad = subprocess.run(
        [*cmd, "--config", str(tmp_path / "none.xml"), "--out", str(out)], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "none.xml" in bad.stderr
