"""Installed as documented: the last off path needs only [hifu.output], a control socket whose
group cannot be set stops start-up, `niuts ctl` finds the installed socket without flags, and
the unit and installer carry the hardening the issue names."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import tomllib

import pytest
import tomli_w

from niuts_daemon.config import parse_config
from niuts_daemon.operator import server
from simroom.devices.modbus_module import OutputModule, SimModbusModule
from tests.paths import REPO


async def test_safe_off_works_from_only_the_output_section_of_a_broken_config(tmp_path):
    sim = await SimModbusModule(OutputModule()).start()
    try:
        sim.module._set_outputs(1000, True)
        path = tmp_path / "broken.toml"
        path.write_text(
            tomli_w.dumps(
                {
                    "service": {"frame_rte_hz": 30},  # misspelled: the daemon would refuse this file
                    "robot": "nonsense",
                    "hifu": {"output": {"backend": "modbus", "host": "127.0.0.1", "port": sim.port}},
                }
            )
        )
        p = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "niuts_daemon.cli",
            "safe-off",
            "--config",
            str(path),
            cwd=REPO,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        out, err = await asyncio.wait_for(p.communicate(), 60)
        assert p.returncode == 0, err
        assert not sim.module.powered
    finally:
        await sim.stop()


async def test_a_control_socket_whose_group_cannot_be_set_stops_start_up(tmp_path):
    """Service.start opens the socket before READY; an OSError there is a failed start-up (exit 1)."""
    from types import SimpleNamespace

    from niuts_daemon.config import ControlConfig

    cfg = ControlConfig(socket=str(tmp_path / "c.sock"), group="no-such-group-niuts")
    srv = server.ControlServer(SimpleNamespace(ops=None), cfg)
    with pytest.raises(OSError, match="no-such-group-niuts"):
        await srv.start()
    assert not (tmp_path / "c.sock").exists()  # nobody can connect to a socket of the wrong group


def test_ctl_finds_the_installed_socket_without_flags(tmp_path, monkeypatch):
    import socket

    path = tmp_path / "control.sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(path))
    try:
        monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
        monkeypatch.setattr(server, "INSTALLED_SOCKET", path)
        assert server.default_socket_path() == path
    finally:
        s.close()


def test_the_unit_and_installer_carry_the_hardening():
    unit = (REPO / "systemd" / "niuts.service").read_text()
    for line in (
        "UMask=0027",
        "WorkingDirectory=/var/lib/niuts",
        "StateDirectory=niuts",
        "SystemCallFilter=@system-service",
        "ProtectProc=invisible",
        "LimitRTPRIO=70",
        "CPUSchedulingResetOnFork=yes",
    ):
        assert line in unit.splitlines(), line
    inst = (REPO / "systemd" / "install.sh").read_text()
    assert "usermod --append --groups niuts-op niuts" in inst
    for edit in ("auto_track = false", "auto_follow = false", 'socket = "/run/niuts/control.sock"'):
        assert edit in inst, edit


def test_the_installers_config_edits_apply_to_the_shipped_config(tmp_path):
    """The sed line of install.sh, run on config.toml: the installed config is valid and safe."""
    inst = (REPO / "systemd" / "install.sh").read_text()
    sed = next(line.strip() for line in inst.splitlines() if line.strip().startswith("sed -i 's/^allow_service_user"))
    cfg = tmp_path / "config.toml"
    cfg.write_text((REPO / "config.toml").read_text())
    subprocess.run(sed.replace("/etc/niuts/config.toml", str(cfg)), shell=True, check=True)
    c = parse_config(tomllib.loads(cfg.read_text()))
    assert c.service.auto_track is False and c.service.auto_follow is False
    assert c.control.socket == "/run/niuts/control.sock" and c.control.group == "niuts-op"
    assert c.control.allow_service_user is False and c.control.operator_groups == ["niuts-op"]
