"""The live snapshot board and the OpenIGTLink server for 3D Slicer, with pyigtl as the client:
the images are placed in 3-D where the target really is, the transforms match the simulator's
ground truth, and the server drops snapshots for a client that does not read rather than
holding anything up."""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import tomllib

import numpy as np
import pyigtl
import pytest

from niuts_daemon.config import parse_config
from niuts_daemon.service import Service
from niuts_daemon.snapshot import Board
from niuts_daemon.streaming.messages import messages_of, pack
from niuts_daemon.streaming.server import IgtlServer
from tests.helpers.run import run_service
from tests.paths import DEFAULT_CONFIG, REPO


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _meta(seq: int = 1) -> dict:
    m = np.eye(4)
    m[:3, 3] = [10.0, 20.0, 30.0]
    return {
        "seq": seq,
        "mode": "ARMED",
        "power": {"state": "unknown", "level": None, "enable": None},
        "servo_error_mm": 0.25,
        "faults": {},
        "planes": [
            {"name": "center", "correlation": 0.9, "image_to_reference": (m @ np.diag([0.2, 0.3, 1, 1])).tolist()}
        ],
        "transforms": {"TargetToReference": m.tolist(), "FocusToReference": None},
    }


def test_the_board_gives_each_snapshot_once_and_leaves_out_an_image_of_another_size(tmp_path):
    board = Board(tmp_path / "b", [(3, 4), (2, 2)], create=True)
    reader = Board(tmp_path / "b")
    try:
        assert reader.read() is None  # nothing published yet
        img = np.arange(12, dtype=np.uint8).reshape(3, 4)
        board.publish({"seq": 1, "x": float("nan"), "v": np.float32(2.5)}, [img, np.zeros((5, 5), np.uint8)])
        meta, images = reader.read()
        assert meta == {"seq": 1, "x": None, "v": 2.5}  # NaN is null: a browser's JSON.parse rejects NaN
        assert np.array_equal(images[0], img) and images[1] is None
        assert reader.read() is None  # read once
        board.publish({"seq": 2}, [img, np.ones((2, 2), np.uint8)])
        board.publish({"seq": 3}, [img, np.ones((2, 2), np.uint8)])
        assert reader.read()[0]["seq"] == 3  # the newest; the one in between is dropped
    finally:
        reader.close()
        board.close(unlink=True)
    assert not (tmp_path / "b").exists()


def test_the_messages_carry_the_image_placed_by_its_matrix_and_unknown_stays_unknown():
    img = np.full((30, 40), 7, np.uint8)
    msgs = messages_of(_meta(), [img])
    by = {m.device_name: m for m in msgs}
    assert set(by) >= {"Image_center", "TargetToReference", "Mode", "Power", "ServoErrorMm", "Correlation_center"}
    assert "FocusToReference" not in by  # unknown this cycle: left out, not sent as identity
    data = pack(msgs)
    got, at = [], 0
    while at < len(data):
        fields = pyigtl.MessageBase.parse_header(data[at : at + 58])
        msg = pyigtl.MessageBase.create_message(fields["message_type"])
        msg.unpack(fields, data[at + 58 : at + 58 + fields["body_size"]])
        got.append(msg)
        at += 58 + fields["body_size"]
    im = next(m for m in got if m.device_name == "Image_center")
    assert im.image.shape[-2:] == (30, 40)
    # the pixel (i, j) = (5, 10) lands where ImageToReference says, in Slicer's RAS as sent
    want = np.asarray(_meta()["planes"][0]["image_to_reference"]) @ [5, 10, 0, 1]
    assert np.allclose(np.asarray(im.ijk_to_world_matrix) @ [5, 10, 0, 1], want, atol=1e-3)
    strings = {m.device_name: m.string for m in got if isinstance(m, pyigtl.StringMessage)}
    assert strings["Power"] == "unknown" and strings["Mode"] == "ARMED" and strings["ServoErrorMm"] == "0.250"
    assert got[-1].device_name == "Status" and json.loads(got[-1].string)["seq"] == 1


async def test_a_client_that_does_not_read_gets_its_snapshots_dropped(tmp_path):
    board = Board(tmp_path / "b", [(300, 400)], create=True)
    srv = IgtlServer(Board(tmp_path / "b"), "127.0.0.1", 0)
    port = await srv.start()
    stop = asyncio.Event()
    task = asyncio.create_task(srv.run(stop))
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # and it never reads
    try:
        img = np.random.default_rng(0).integers(0, 255, (300, 400), dtype=np.uint8)
        for k in range(200):
            board.publish(_meta(k + 1) | {"planes": [_meta()["planes"][0]]}, [img])
            await asyncio.sleep(0.006)
        (c,) = srv.clients
        assert c.dropped > 0 and c.sent < 200
        assert c.writer.transport.get_write_buffer_size() < 2 * 4 * 1024 * 1024
    finally:
        sock.close()
        stop.set()
        await task
        await srv.close()
        srv.board.close()
        board.close(unlink=True)


def _cfg(port: int):
    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["streaming"] = {"enabled": True, "host": "127.0.0.1", "port": port}
    return parse_config(d)


def _snapshots(path) -> list[dict]:
    """The client's messages grouped into snapshots (each ends with its Status string)."""
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert "first_image" in lines[0], lines[0]
    snaps, cur = [], {}
    for rec in lines[1:]:
        cur[rec["device"]] = rec
        if rec["device"] == "Status":
            snaps.append(cur | {"status": json.loads(rec["string"])})
            cur = {}
    return snaps


@pytest.mark.timeout(180)
async def test_slicer_gets_both_planes_placed_in_3d_and_transforms_matching_the_ground_truth(tmp_path):
    port = _free_port()
    svc = Service(_cfg(port))
    out = tmp_path / "igtl.jsonl"

    async def during(s: Service) -> None:
        await asyncio.sleep(1.0)  # tracking settles
        client = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.helpers.igtl_client", str(port), "4", str(out), cwd=REPO
        )
        assert await asyncio.wait_for(client.wait(), 60) == 0
        s.stop_event.set()  # done: the run's duration is only a bound, for a loaded machine

    assert await run_service(svc, 90.0, during) == 0
    snaps = _snapshots(out)
    assert len(snaps) > 10, len(snaps)  # 4 s at up to 30 snapshots/s; a busy client drops some
    errs, in_plane, vecs = [], [], []
    for sn in snaps:
        truth = sn["status"].get("truth_mm")
        assert truth is not None  # the simulator's frames carry it
        truth = np.asarray(truth)
        for plane in ("center", "lateral"):
            im = sn[f"Image_{plane}"]
            assert im["shape"][-2:] == [300, 400] and im["mean"] > 1
            m = np.asarray(im["matrix"])
            u, v, _, _ = np.linalg.solve(m, np.append(truth, 1.0))
            assert 0 <= u < 400 and 0 <= v < 300  # the target is on the image where Slicer puts it
            match = sn["status"]["match_px"][plane]
            if match is not None:  # where the target shows in the image, placed in 3-D by the IMAGE's matrix
                d = (m @ [match[0], match[1], 0.0, 1.0])[:3] - truth
                n = m[:3, 2] / np.linalg.norm(m[:3, 2])
                in_plane.append(np.linalg.norm(d - n * (d @ n)))  # the other plane sees the out-of-plane part
        if "TargetToReference" in sn:
            errs.append(np.linalg.norm(np.asarray(sn["TargetToReference"]["matrix"])[:3, 3] - truth))
            vecs.append(np.asarray(sn["TargetToReference"]["matrix"])[:3, 3] - truth)
        assert {"ProbeToReference", "FocusToReference", "Mode", "Power", "Correlation_center"} <= set(sn)
    errs = np.asarray(errs)
    print("target - truth: mean", np.mean(vecs, axis=0), "sd", np.std(vecs, axis=0))
    assert len(errs) >= 5, len(errs)  # sent whenever the estimate is trusted (a loaded machine loses some)
    # poses against the ground truth: issue 17's 0.5 mm, for the median; the tail is the tracker's
    # own jitter along the breathing (sd ~0.4 mm along x here), which these messages only carry
    assert np.median(errs) < 0.5 and np.percentile(errs, 90) < 1.0, (np.median(errs), np.percentile(errs, 90))
    assert len(in_plane) >= 10, len(in_plane)
    print(
        f"{len(snaps)} snapshots; target vs truth median {np.median(errs):.3f} mm, image placement median {np.median(in_plane):.3f} mm"
    )
    assert np.median(in_plane) < 0.5 and np.percentile(in_plane, 90) < 1.0, (
        np.median(in_plane),
        np.percentile(in_plane, 90),
    )
