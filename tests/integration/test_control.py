"""The control socket: the request parser (fuzzed), peer credentials and who may arm, limits,
STOP first, and `niuts ctl` against a running service."""

from __future__ import annotations

import asyncio
import json
import os
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from niuts_daemon.config import ControlConfig, parse_config
from niuts_daemon.operator import requests as P
from niuts_daemon.operator.server import Peer, is_operator
from niuts_daemon.service import Service
from tests.helpers.run import run_ctl
from tests.paths import DEFAULT_CONFIG, REPO

#: the room configuration for a small machine (15 frames/s, 25 ms budget): on a loaded 2-core
#: machine the built-in room at 30 frames/s latches late frames faster than an operator can arm
SIM_ROOM_CONFIG = REPO / "examples" / "sim-room.toml"

# -- the parser ---------------------------------------------------------------------------

VALID = [
    b'{"id": 1, "cmd": "status"}',
    b'{"cmd": "arm"}',
    b'{"id": "x", "cmd": "follow", "on": true}',
    b'{"id": 2, "cmd": "plan", "spots": [{"offset_mm": [0, 0, 1], "level": 0.5, "dwell_s": 2}]}',
    b'{"id": 3, "cmd": "template", "seconds": 10, "rois": [[1, 2, 30, 30], [3, 4, 30, 30]]}',
    b'{"id": 4, "cmd": "watch", "hz": 2}',
]

scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=10))
json_values = st.one_of(
    scalars,
    st.lists(scalars, max_size=5),
    st.dictionaries(st.text(max_size=6), scalars, max_size=3),
    st.lists(
        st.dictionaries(
            st.sampled_from(["offset_mm", "level", "dwell_s", "x"]),
            st.one_of(scalars, st.lists(st.floats(), max_size=4)),
            max_size=4,
        ),
        max_size=3,
    ),
)
requests_like = st.fixed_dictionaries(
    {"cmd": st.sampled_from(P.COMMANDS + ("nope", "", "STOP"))},
    optional={
        "id": json_values,
        "on": scalars,
        "hz": scalars,
        "seconds": scalars,
        "rois": json_values,
        "spots": json_values,
        "name": scalars,
        "extra": scalars,
    },
)


def _mutate(data: bytes, cuts: list[int], junk: bytes) -> bytes:
    out = bytearray(data)
    for c in cuts:
        if out:
            i = c % len(out)
            out[i : i + 1] = junk[:1] if junk else b""
    return bytes(out)


inputs = st.one_of(
    st.binary(max_size=300),
    requests_like.map(lambda d: json.dumps(d).encode()),
    st.builds(_mutate, st.sampled_from(VALID), st.lists(st.integers(0, 500), max_size=4), st.binary(max_size=2)),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.text(max_size=200).map(str.encode),
)


@pytest.mark.timeout(1200)
@settings(
    max_examples=int(os.environ.get("NIUTS_FUZZ_EXAMPLES", 100_000)),
    deadline=None,
    suppress_health_check=list(HealthCheck),
    database=None,
)
@given(inputs)
def test_the_parser_survives_a_fuzzing_run_of_100000_inputs(data):
    """Whatever the bytes: a validated request, or a RequestError naming what is wrong."""
    try:
        req = P.parse_request(data)
    except P.RequestError as exc:
        assert exc.code in {"too_large", "not_utf8", "not_json", "not_object", "invalid", "unknown_command"}
        assert exc.message
        return
    assert req.cmd in P.COMMANDS


def test_the_parser_names_what_is_wrong():
    with pytest.raises(P.RequestError, match="unknown command 'fly'") as e:
        P.parse_request(b'{"id": 5, "cmd": "fly"}')
    assert e.value.id == 5 and e.value.code == "unknown_command"
    with pytest.raises(P.RequestError, match="follow: on: Field required"):
        P.parse_request(b'{"cmd": "follow"}')
    with pytest.raises(P.RequestError, match="spots.0.level"):
        P.parse_request(b'{"cmd": "plan", "spots": [{"offset_mm": [0,0,0], "level": 1.5, "dwell_s": 1}]}')
    with pytest.raises(P.RequestError, match="not JSON"):
        P.parse_request(b'{"cmd": "plan", "spots": [{"offset_mm": [NaN,0,0], "level": 0.5, "dwell_s": 1}]}')
    with pytest.raises(P.RequestError, match="over the limit"):
        P.parse_request(b" " * 20000)
    assert P.parse_request(b'{"id": 1, "cmd": "stop"}').cmd == "stop"


def test_who_is_an_operator():
    me = Peer(pid=1, uid=1000, gid=1000, groups=(1000, 20))
    cfg = ControlConfig(allow_service_user=False, operator_groups=["20"])
    assert is_operator(me, cfg, service_uid=999)[0]  # by a supplementary group
    cfg = ControlConfig(allow_service_user=False, operator_users=["4242"])
    ok, why = is_operator(me, cfg, service_uid=999)
    assert not ok and "uid 1000" in why and "not an operator" in why
    assert is_operator(me, ControlConfig(), service_uid=1000)[0]  # the service's own user


# -- a running service ----------------------------------------------------------------------


def _cfg(sock, base=DEFAULT_CONFIG, **control):
    d = tomllib.loads(base.read_text())
    d["control"] = {"socket": str(sock), **control}
    return parse_config(d)


class Client:
    def __init__(self, reader, writer):
        self.r, self.w = reader, writer

    @classmethod
    async def open(cls, path):
        return cls(*await asyncio.open_unix_connection(str(path)))

    async def send(self, obj) -> None:
        self.w.write((obj if isinstance(obj, bytes) else json.dumps(obj).encode()) + b"\n")
        await self.w.drain()

    async def read(self, timeout=10.0) -> dict:
        line = await asyncio.wait_for(self.r.readline(), timeout)
        assert line, "connection closed"
        return json.loads(line)

    async def call(self, obj) -> dict:
        await self.send(obj)
        while True:
            r = await self.read()
            if r.get("id") == obj.get("id") and "ok" in r:
                return r

    def close(self):
        self.w.close()


async def _with_service(cfg, body):
    svc = Service(cfg, control=True)
    task = asyncio.create_task(svc.run())
    try:
        t_end = asyncio.get_running_loop().time() + 60
        while svc.control is None or svc.cycle.latest is None:
            assert not task.done(), task.result()
            assert asyncio.get_running_loop().time() < t_end, f"no cycle: {svc.supervisor.faults}"
            await asyncio.sleep(0.05)
        return await body(svc)
    finally:
        svc.stop_event.set()
        await task


async def test_another_users_connection_is_refused_for_arming_but_may_stop(tmp_path):
    """The config names only another user (and not the service's own): this connection's
    peer credentials (SO_PEERCRED) are then another user's, as far as the daemon knows."""
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock, allow_service_user=False, operator_users=["4242"])

    async def body(svc):
        assert oct(os.stat(sock).st_mode & 0o777) == "0o660"
        c = await Client.open(sock)
        r = await c.call({"id": 1, "cmd": "arm"})
        assert not r["ok"] and r["error"]["code"] == "not_authorized"
        assert f"uid {os.getuid()}" in r["error"]["message"]
        assert svc.supervisor.mode.value == "DISARMED"
        for cmd in ("fire", "acknowledge", "shutdown"):
            r = await c.call({"id": cmd, "cmd": cmd})
            assert r["error"]["code"] == "not_authorized", cmd
        assert not svc.stop_event.is_set()
        r = await c.call({"id": 2, "cmd": "status"})
        assert r["ok"] and r["result"]["mode"] == "DISARMED"
        r = await c.call({"id": 3, "cmd": "stop"})
        assert r["ok"]
        c.close()

    await _with_service(cfg, body)


async def test_bad_requests_get_clear_errors_and_change_nothing(tmp_path):
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock, max_request_bytes=1024, rate_per_s=5, rate_burst=5)

    async def body(svc):
        c = await Client.open(sock)
        await c.send(b"this is not json")
        r = await c.read()
        assert r["error"]["code"] == "not_json"
        await c.send({"id": 9, "cmd": "launch"})
        r = await c.read()
        assert r["id"] == 9 and r["error"]["code"] == "unknown_command" and "launch" in r["error"]["message"]
        await c.send({"id": 10, "cmd": "arm", "force": True})
        r = await c.read()
        assert r["error"]["code"] == "invalid" and "force" in r["error"]["message"]
        assert svc.supervisor.mode.value == "DISARMED"
        # rate limit: the burst of 5 and then refusals; STOP is never limited
        for i in range(8):
            await c.send({"id": i, "cmd": "status"})
        codes = [(await c.read()).get("error", {}).get("code") for _ in range(8)]
        assert codes.count("rate_limited") >= 2
        r = await c.call({"id": "s", "cmd": "stop"})
        assert r["ok"]
        # too large: refused, and the connection closed
        c2 = await Client.open(sock)
        await c2.send(b'{"cmd": "status", "pad": "' + b"x" * 3000 + b'"}')
        r = await c2.read()
        assert r["error"]["code"] == "too_large"
        assert await asyncio.wait_for(c2.r.readline(), 5) == b""
        # several clients at once, and the service is unharmed
        cs = [await Client.open(sock) for _ in range(4)]
        rs = await asyncio.gather(*(x.call({"id": k, "cmd": "status"}) for k, x in enumerate(cs)))
        assert all(r["ok"] for r in rs)
        for x in [c, *cs]:
            x.close()

    await _with_service(cfg, body)


async def test_stop_is_answered_first_and_drops_what_is_queued(tmp_path):
    sock = tmp_path / "c.sock"

    async def body(svc):
        c = await Client.open(sock)
        batch = b"".join(json.dumps({"id": f"a{i}", "cmd": "follow", "on": True}).encode() + b"\n" for i in range(5))
        await c.send(batch + json.dumps({"id": "stop", "cmd": "stop"}).encode())
        replies = [await c.read() for _ in range(6)]
        ids = [r["id"] for r in replies]
        assert "stop" in ids
        before_stop = replies[: ids.index("stop")]
        assert len(before_stop) <= 1  # at most the one command the queue had already started
        assert svc.supervisor.mode.value == "DISARMED"
        cancelled = [r for r in replies if r.get("error", {}).get("code") == "cancelled"]
        assert len(cancelled) >= 4 and all("cancelled by STOP" in r["error"]["message"] for r in cancelled)
        c.close()

    await _with_service(_cfg(sock), body)


async def test_ctl_drives_the_daemon(tmp_path):
    """`niuts ctl` as a separate process: status, arm, fire (refused with the reason), stop."""
    sock = tmp_path / "c.sock"

    async def ctl(*args):
        return await run_ctl(sock, *args)

    async def body(svc):
        rc, out, _ = await ctl("status")
        assert rc == 0 and "mode DISARMED" in out and "plane center" in out
        rc, out, _ = await ctl("--json", "status")
        assert rc == 0 and json.loads(out)["mode"] == "DISARMED"
        rc, _, err = await ctl("fire")
        assert rc == 1 and "arm first" in err
        # as an operator would: acknowledge and arm again after a late frame this machine latched,
        # until the daemon is armed (each `niuts ctl` is a new Python process: seconds under load)
        t_end = asyncio.get_running_loop().time() + 60
        while True:
            await ctl("ack")
            rc, out, err = await ctl("arm")
            if rc == 0 and svc.supervisor.mode.value == "ARMED":
                break
            assert asyncio.get_running_loop().time() < t_end, f"never armed: {err or svc.supervisor.faults}"
        assert rc == 0, err
        assert svc.supervisor.mode.value == "ARMED"
        rc, _, _ = await ctl("stop")
        assert rc == 0 and svc.supervisor.mode.value == "DISARMED"

    await _with_service(_cfg(sock, SIM_ROOM_CONFIG), body)
    rc, _, err = await ctl("status")
    assert rc == 3 and "no daemon" in err


async def test_an_absolute_plan_s_planning_scan_is_read_off_the_loop_and_a_corrupt_one_refused_by_name(tmp_path):
    """The control server reads a plan's planning scan in a thread of its own (tens of MB,
    gzip'd, would stall the cycles on the event loop); a file that cannot be read is refused,
    naming it, and no plan is loaded (the thread ends: the suite's leak check)."""
    sock = tmp_path / "c.sock"
    cfg = _cfg(sock)
    junk = tmp_path / "junk.nrrd"
    junk.write_bytes(b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 9 9 9\nencoding: gzip\n\n\x1f\x8b garbage")
    spot = {"focus_mm": [0.0, 0.0, 60.0], "level": 0.5, "duration_s": 0.3, "cooling_s": 0.1}
    req = {"id": 1, "cmd": "plan", "format": "niuts-absolute-plan", "version": 1, "name": "p", "spots": [spot]}

    async def body(svc):
        c = await Client.open(sock)
        r = await c.call({**req, "volume": str(junk)})
        assert not r["ok"] and r["error"]["code"] == "refused", r
        assert "junk.nrrd" in r["error"]["message"] and "cannot be read" in r["error"]["message"]
        assert svc.ops.controls.absolute is None and svc.supervisor.mode.value == "DISARMED"
        r = await c.call({**req, "id": 2})  # the same plan without its scan loads
        assert r["ok"] and svc.ops.controls.absolute is not None, r
        c.close()

    await _with_service(cfg, body)
