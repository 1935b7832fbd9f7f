"""Frame sources: PLUS sequences, recordings, replay, V4L2, OpenIGTLink, and stream health."""

from __future__ import annotations

import asyncio
import re
import socket
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.base import DeviceState, Frame
from drivers.imaging import v4l2
from drivers.imaging.health import FrameHealth
from drivers.imaging.igtl import IgtlSource
from drivers.imaging.plus import read_sequence, write_sequence
from drivers.imaging.recording import open_recording
from drivers.imaging.replay import ReplaySource
from niuts_daemon.config import PlaneConfig
from niuts_daemon.devices import plane_spec
from niuts_daemon.errors import DeviceNotConnected, FrameError
from tests.paths import REPO

PLUS = REPO.parent / "shared" / "data" / "plus" / "TestImages"
SEQUENCES = sorted(PLUS.glob("*.igs.*")) if PLUS.exists() else []
needs_plus = pytest.mark.skipif(not SEQUENCES, reason="shared PLUS data not present")

I2P = [[1, 0, 0, -60], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]


def _open(cls, p: PlaneConfig):
    """A frame source of class ``cls`` for plane ``p``, built as the service builds it."""
    return cls(p.source, plane_spec(p, 0))


def plane(source: dict, w=400, h=300) -> PlaneConfig:
    return PlaneConfig.model_validate(
        {
            "name": "p",
            "source": source,
            "width_px": w,
            "height_px": h,
            "spacing_mm": [0.3, 0.3],
            "image_to_probe": I2P,
            "roi_px": [0, 0, 16, 16],
        }
    )


def _header(path: Path) -> dict[str, str]:
    data = path.read_bytes()
    end = data.find(b"ElementDataFile") if path.suffix == ".mha" else data.find(b"\n\n")
    text = data[:end].decode("latin-1")
    sep = "=" if path.suffix == ".mha" else ":"
    out = {}
    for line in text.splitlines():
        if ":=" in line:
            k, v = line.split(":=", 1)
        elif sep in line:
            k, v = line.split(sep, 1)
        else:
            continue
        out[k.strip()] = v.strip()
    return out


@needs_plus
@pytest.mark.parametrize("path", SEQUENCES, ids=lambda p: p.name)
def test_plus_sequences_match_their_headers(path):
    hdr = _header(path)
    seq = read_sequence(path)
    w, h, n = [int(x) for x in (hdr.get("DimSize") or hdr["sizes"]).split()]
    assert seq.frames.shape == (n, h, w) and seq.frames.dtype == np.uint8
    stamps = [float(hdr[f"Seq_Frame{i:04d}_Timestamp"]) for i in range(n)]
    np.testing.assert_allclose(seq.timestamps, stamps)
    assert np.all(np.diff(seq.timestamps) >= 0)
    names = {m.group(1) for k in hdr if (m := re.match(r"Seq_Frame0000_(\w+Transform)$", k))}
    for name in names:
        mats, ok = seq.transform(name)
        for i in (0, n - 1):
            expect = np.asarray(hdr[f"Seq_Frame{i:04d}_{name}"].split(), dtype=float).reshape(4, 4)
            np.testing.assert_allclose(mats[i], expect)
            assert ok[i] == (hdr.get(f"Seq_Frame{i:04d}_{name}Status", "OK") == "OK")


@needs_plus
def test_plus_frames_are_flipped_to_mf_like_plus():
    path = PLUS / "USTC_FrameGrabber_TemplateTranslationData.igs.mha"  # stored MN
    data = path.read_bytes()
    body = data[data.find(b"\n", data.find(b"ElementDataFile")) + 1 :]
    raw = np.frombuffer(zlib.decompress(body), np.uint8)[: 640 * 480].reshape(480, 640)
    seq = read_sequence(path)
    assert seq.orientation == "MN"
    np.testing.assert_array_equal(seq.frames[0], raw[::-1, :])
    positions = seq.values("TemplatePosition")
    assert positions[1] == pytest.approx(0.615403)


@needs_plus
def test_truncated_plus_sequence_names_the_file_and_frame(tmp_path):
    src = PLUS / "USTC_FrameGrabber_TemplateTranslationData.igs.mha"
    cut = tmp_path / "cut.igs.mha"
    cut.write_bytes(src.read_bytes()[:900_000])
    with pytest.raises(FrameError) as ei:
        read_sequence(cut)
    msg = str(ei.value)
    assert "cut.igs.mha" in msg and "truncated" in msg and re.search(r"frame \d+ of 100", msg)


def test_plus_write_read_round_trip_and_bad_headers(tmp_path):
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, (5, 30, 40), dtype=np.uint8)
    p = tmp_path / "s.igs.mha"
    write_sequence(p, frames, [0.0, 0.05, 0.1, 0.15, 0.2], (0.3, 0.3), [{"X": str(i)} for i in range(5)])
    seq = read_sequence(p)
    np.testing.assert_array_equal(seq.frames, frames)
    assert seq.spacing == (0.3, 0.3) and list(seq.values("X")) == [0, 1, 2, 3, 4]
    bad = tmp_path / "bad.mha"
    bad.write_bytes(
        b"ObjectType = Image\nDimSize = 4 4\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n" + b"\0" * 64
    )
    with pytest.raises(FrameError, match="bad.mha.*unsupported pixel type"):
        read_sequence(bad)
    junk = tmp_path / "junk.mha"
    junk.write_bytes(b"\x89PNG\r\n")
    with pytest.raises(FrameError, match="junk.mha"):
        read_sequence(junk)


def test_png_folder_and_video_file_recordings(tmp_path):
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (60, 80), dtype=np.uint8) for _ in range(6)]
    folder = tmp_path / "png"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    rec = open_recording(folder, fps=20)
    got = list(rec.frames())
    assert rec.kind == "folder" and rec.length == 6
    assert [t for _, t, _ in got] == pytest.approx([i / 20 for i in range(6)])
    for (_, _, img), f in zip(got, frames, strict=True):
        np.testing.assert_array_equal(img, f)

    video = tmp_path / "v.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, (80, 60))
    for f in frames:
        wr.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    wr.release()
    rec = open_recording(video)
    got = list(rec.frames())
    assert rec.kind == "video" and len(got) == 6 and rec.fps == pytest.approx(25)
    assert got[0][2].shape == (60, 80) and got[0][2].dtype == np.uint8
    assert np.abs(got[0][2].astype(int) - frames[0]).mean() < 20  # lossy, but the same picture

    (folder / "003.png").write_bytes(b"not a png")
    with pytest.raises(FrameError, match="003.png"):
        list(open_recording(folder).frames())
    with pytest.raises(FrameError, match="no such file"):
        open_recording(tmp_path / "missing.avi")


async def test_replay_paces_at_the_recordings_timestamps(tmp_path):
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 255, (10, 300, 400), dtype=np.uint8)
    p = tmp_path / "r.igs.mha"
    write_sequence(p, frames, np.arange(10) * 0.05)
    src = _open(ReplaySource, plane({"backend": "replay", "path": str(p)}))
    await src.connect()
    await src.activate()
    try:
        t0 = time.monotonic()
        got = [await asyncio.wait_for(src.next_frame(), 1.0) for _ in range(10)]
        dt = time.monotonic() - t0
    finally:
        await src.close()
    assert 0.4 < dt < 1.0  # 9 intervals of 50 ms, plus scheduling slack
    np.testing.assert_array_equal(got[5].image, frames[5])
    assert [f.seq for f in got] == list(range(1, 11))
    assert src.state is DeviceState.CLOSED


async def test_replay_of_a_wrong_size_is_a_clear_error(tmp_path):
    p = tmp_path / "small.igs.mha"
    write_sequence(p, np.full((2, 30, 40), 100, np.uint8), [0, 0.1])
    src = _open(ReplaySource, plane({"backend": "replay", "path": str(p), "pace": "fast"}))
    await src.connect()
    await src.activate()
    with pytest.raises(FrameError, match="frame size 40x30 != configured 400x300"):
        await src.next_frame()
    await src.close()
    await src.close()  # safe to repeat


def _frame(img, seq, t):
    return Frame("p", seq, t, img, (0.3, 0.3), np.eye(4))


@pytest.mark.parametrize(
    "bad, kind",
    [
        (lambda img: img.copy(), "frozen_stream"),
        (lambda img: np.zeros_like(img), "black_frame"),
        (lambda img: np.full_like(img, 255), "saturated_frame"),
        (lambda img: img[:-10].copy(), "frame_size_change"),
        (lambda img: img.astype(np.uint16), "frame_format_change"),
    ],
)
def test_each_health_fault_on_the_first_bad_frame_then_recovery(bad, kind):
    rng = np.random.default_rng(4)
    h = FrameHealth("p")
    first = rng.integers(10, 240, (60, 80), dtype=np.uint8)
    assert h.check(_frame(first, 1, 0.0)) is None
    assert h.check(_frame(bad(first), 2, 1 / 30)) == kind
    fresh = rng.integers(10, 240, (60, 80), dtype=np.uint8)
    assert h.check(_frame(fresh, 3, 2 / 30)) is None and h.active is None


def test_timestamps_going_backwards_is_a_fault():
    rng = np.random.default_rng(5)
    h = FrameHealth("p")
    h.check(_frame(rng.integers(10, 240, (20, 20), dtype=np.uint8), 1, 10.0))
    assert h.check(_frame(rng.integers(10, 240, (20, 20), dtype=np.uint8), 2, 9.9)) == "frame_time_backwards"


async def test_v4l2_missing_device_is_a_clear_error_and_retry_is_clean():
    src = _open(v4l2.V4l2Source, plane({"backend": "v4l2", "device": "/dev/video97"}))
    for _ in range(2):
        with pytest.raises(DeviceNotConnected, match="/dev/video97 does not exist"):
            await src.connect()
        assert src.state is DeviceState.UNCONFIGURED
    await src.close()
    with pytest.raises(DeviceNotConnected):
        await src.next_frame()


def test_v4l2_usb_selection_through_sysfs(tmp_path):
    def node(n, vid, pid, serial, index="0"):
        usb = tmp_path / "devices" / f"usb{n}"
        intf = usb / f"{n}-1:1.0"
        intf.mkdir(parents=True)
        (usb / "idVendor").write_text(vid + "\n")
        (usb / "idProduct").write_text(pid + "\n")
        (usb / "serial").write_text(serial + "\n")
        v = tmp_path / "class" / "video4linux" / f"video{n}"
        v.mkdir(parents=True)
        (v / "device").symlink_to(intf)
        (v / "index").write_text(index)

    node(0, "2b77", "3301", "AV1")
    node(1, "2b77", "3301", "AV1", index="1")  # the metadata node of the same grabber
    node(2, "2b77", "3301", "AV2")
    node(3, "046d", "0825", "X")
    o = plane({"backend": "v4l2", "usb_vendor": "2B77", "usb_product": "3301", "usb_serial": "AV2"}).source
    assert v4l2.resolve_device(o, tmp_path) == "/dev/video2"
    o = plane({"backend": "v4l2", "usb_vendor": "2b77"}).source
    with pytest.raises(DeviceNotConnected, match="several grabbers"):
        v4l2.resolve_device(o, tmp_path)
    o = plane({"backend": "v4l2", "usb_vendor": "1234"}).source
    with pytest.raises(DeviceNotConnected, match="no video capture device with USB id 1234"):
        v4l2.resolve_device(o, tmp_path)


def test_v4l2_processing_grey_crop_and_studio_swing():
    screen = np.zeros((1080, 1920, 3), np.uint8)
    screen[100:400, 500:900] = (16, 16, 16)
    screen[200, 600] = (235, 235, 235)
    out = v4l2.process(screen, (500, 100, 400, 300), v4l2.studio_swing_lut())
    assert out.shape == (300, 400) and out.dtype == np.uint8
    assert out[0, 0] == 0 and out[100, 100] == 255
    with pytest.raises(ValueError, match="outside"):
        v4l2.process(screen, (1800, 0, 400, 300), None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_igtl_client_receives_images_from_a_pyigtl_server_and_reconnects():
    port = _free_port()
    cmd = [sys.executable, "-m", "tests.helpers.igtl_server", str(port), "50"]
    server = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
    src = _open(IgtlSource, plane({"backend": "igtl", "port": port, "reconnect_s": 0.1}))
    try:
        assert server.stdout.readline().strip() == "ready"
        await src.connect()
        await src.activate()
        f1 = await asyncio.wait_for(src.next_frame(), 3.0)
        f2 = await asyncio.wait_for(src.next_frame(), 3.0)
        assert f1.image.shape == (300, 400) and f1.image.dtype == np.uint8 and f2.seq > f1.seq
        server.kill()
        server.wait()
        server = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
        assert server.stdout.readline().strip() == "ready"
        src._latest = None
        f3 = await asyncio.wait_for(src.next_frame(), 5.0)
        assert f3.seq > f2.seq
    finally:
        await src.close()
        server.kill()
        server.wait()


async def test_igtl_no_server_is_a_clear_error():
    port = _free_port()
    src = _open(IgtlSource, plane({"backend": "igtl", "port": port}))
    with pytest.raises(DeviceNotConnected, match=f"cannot connect to OpenIGTLink server 127.0.0.1:{port}"):
        await src.connect()
    await src.close()
