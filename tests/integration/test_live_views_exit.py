"""A live view ends with the service that started it, however the service ends: SIGKILL
included (a view left behind holds its port and its board, and shows a session that is gone)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import pytest
import tomli_w

from tests.paths import DEFAULT_CONFIG, REPO

PARENT = textwrap.dedent(
    """
    import sys, time
    from niuts_daemon.live import LiveViews

    class Svc:  # what LiveViews.start reads of the service: its configuration
        def __init__(self, cfg):
            self.cfg = cfg

    from niuts_daemon.config import load_config
    cfg = load_config(sys.argv[1])
    views = LiveViews(Svc(cfg))
    views.start()
    print("pids", " ".join(str(p.pid) for _, p in views.procs), flush=True)
    time.sleep(600)
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gone(pid: int) -> bool:
    """Exited: no such process, or a zombie nobody has reaped yet."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM"])
def test_the_views_stop_when_the_service_process_ends(tmp_path, how):
    cfg = tomllib.loads(Path(DEFAULT_CONFIG).read_text())
    cfg["streaming"] = {"enabled": True, "host": "127.0.0.1", "port": _free_port()}
    cfg["web"] = {**cfg.get("web", {}), "enabled": True, "host": "127.0.0.1", "port": 0}
    path = tmp_path / "c.toml"
    path.write_text(tomli_w.dumps(cfg))
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True, stderr=subprocess.PIPE
    )
    try:
        line = ""
        while not line.startswith("pids") and parent.poll() is None:  # the views print to the same stdout
            line = parent.stdout.readline()
        pids = [int(x) for x in line.split()[1:]]
        assert len(pids) == 2, parent.stderr.read() if parent.poll() is not None else pids
        time.sleep(1.0)  # both views up (they do not exit on their own)
        assert not any(_gone(p) for p in pids), "a view exited while its service lived"
        parent.send_signal(getattr(signal, how))
        parent.wait(timeout=10)
        t_end = time.monotonic() + 10
        while not all(_gone(p) for p in pids):
            assert time.monotonic() < t_end, f"views still running 10 s after the service's {how}"
            time.sleep(0.1)
    finally:
        if parent.poll() is None:
            parent.kill()
        for p in pids if "pids" in locals() else []:
            if not _gone(p):
                os.kill(p, signal.SIGKILL)
