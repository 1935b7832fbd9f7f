"""The systemd unit: what a device daemon's unit must have, and `systemd-analyze verify`."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.paths import REPO

UNIT = REPO / "systemd" / "niuts.service"


def _directives() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def test_the_unit_has_what_a_device_daemon_needs():
    d = _directives()
    assert d["Type"] == ["notify"] and d["WatchdogSec"] and d["Restart"] == ["on-failure"]
    assert d["StartLimitBurst"] and d["StartLimitIntervalSec"]
    assert any("safe-off" in v for v in d["ExecStopPost"])
    assert d["User"] == ["niuts"] and set(d["SupplementaryGroups"][0].split()) == {"dialout", "video"}
    assert d["RuntimeDirectory"] == ["niuts"]
    for k, v in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "DevicePolicy": "closed",
        "CapabilityBoundingSet": "",
    }.items():
        assert d[k] == [v], k
    assert set(d["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"}
    assert any("ttyUSB" in v for v in d["DeviceAllow"]) and any("video4linux" in v for v in d["DeviceAllow"])
    text = UNIT.read_text()
    assert "PrivateDevices= is not used" in text and "PrivateNetwork= is not used" in text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_systemd_analyze_verify_passes(tmp_path):
    """As systemd/install.sh does it: the unit with this environment's paths, verified."""
    niuts = Path(sys.executable).with_name("niuts")
    if not niuts.exists():
        pytest.skip("the niuts entry point is not installed next to this Python")
    unit = tmp_path / "niuts.service"
    unit.write_text(UNIT.read_text().replace("/opt/niuts/.venv/bin/niuts", str(niuts)))
    p = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "niuts.service" not in p.stderr, p.stderr  # warnings about our unit fail it too
