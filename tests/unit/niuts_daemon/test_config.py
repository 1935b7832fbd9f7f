"""Configuration: the default file is valid, bad files name every bad key."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

from niuts_daemon.config import ERROR_LIMIT_MM, load_config, parse_config
from niuts_daemon.errors import ConfigError
from tests.paths import DEFAULT_CONFIG


def _default() -> dict:
    return tomllib.loads(DEFAULT_CONFIG.read_text())


def test_default_config_is_valid_and_runs_on_the_simulator():
    cfg = load_config(DEFAULT_CONFIG)
    assert len(cfg.imaging.planes) == 2
    assert {p.source.backend for p in cfg.imaging.planes} == {"sim"}
    assert cfg.target.limit_mm == ERROR_LIMIT_MM["stone"] == 1.5
    assert cfg.service.cycle_budget_ms == 10.0 and cfg.service.frame_rate_hz == 30.0


def test_packaged_default_is_the_repository_file():
    assert load_config(None) == load_config(DEFAULT_CONFIG)


def test_three_problems_are_all_named(tmp_path):
    text = DEFAULT_CONFIG.read_text()
    text = text.replace("frame_rate_hz = 30.0", "frame_rte_hz = 30.0")  # misspelled key
    text = text.replace("search_radius_px = 40", 'search_radius_px = "forty"')  # wrong type
    text = text.replace("gain = 0.7", "gain = 7.0")  # out of range
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config(bad)
    msg = str(ei.value)
    assert str(bad) in msg
    assert "service.frame_rte_hz: unknown key" in msg
    assert "tracking.search_radius_px: wrong type" in msg
    assert "servo.gain" in msg and "less than or equal to 1" in msg
    assert len(ei.value.problems) == 3


def test_config_check_cli_exit_codes(tmp_path):
    ok = subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "config", "check", str(DEFAULT_CONFIG)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert "OK" in ok.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace('kind = "stone"', 'kind = "stoen"'))
    r = subprocess.run(
        [sys.executable, "-m", "niuts_daemon.cli", "config", "check", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1
    assert "target.kind" in r.stderr and "stoen" in r.stderr


@pytest.mark.parametrize(
    "content, expected",
    [
        (b"[service\nframe_rate_hz = 3", "not valid TOML"),
        (b"\xff\xfe\x00garbage", "not UTF-8"),
    ],
)
def test_unparseable_files(tmp_path, content, expected):
    p = tmp_path / "c.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=expected):
        load_config(p)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="cannot read file") as ei:
        load_config(tmp_path / "nope.toml")
    assert "nope.toml" in str(ei.value)


def test_error_limit_never_above_the_papers():
    d = _default()
    d["target"]["error_limit_mm"] = 2.0  # a stone allows at most 1.5 mm
    with pytest.raises(ConfigError, match="exceeds the 1.5 mm limit"):
        parse_config(d)
    d["target"]["kind"] = "tumour"
    assert parse_config(d).target.limit_mm == 2.0


def test_axes_must_cover_joints():
    d = _default()
    d["motion"]["axes"] = d["motion"]["axes"][:2]
    with pytest.raises(ConfigError, match="joints without an axis: \\['Z'\\]"):
        parse_config(d)


def test_rotation_must_be_proper():
    d = _default()
    d["imaging"]["probe_to_ee"][0][0] = -1.0  # a reflection
    with pytest.raises(ConfigError, match="not a proper rotation"):
        parse_config(d)


def test_roi_must_fit_the_image():
    d = _default()
    d["imaging"]["planes"][0]["roi_px"] = [380, 10, 64, 64]
    with pytest.raises(ConfigError, match="does not fit"):
        parse_config(d)


def test_unknown_backend_is_rejected():
    d = _default()
    d["hifu"]["output"]["backend"] = "contec"
    with pytest.raises(ConfigError, match="hifu.output"):
        parse_config(d)


def _problems(d: dict) -> list[str]:
    with pytest.raises(ConfigError) as ei:
        parse_config(d)
    return ei.value.problems


def test_a_misspelt_key_under_any_backend_is_named_by_its_key_path():
    d = _default()
    d["motion"]["axes"][0]["drive"] = {"backend": "cia402", "bus": {"interface": "virtual", "channel": "c"}}
    d["motion"]["axes"][0]["drive"].update(node_id=2, counts_per_unit=100.0, bogus=1)
    d["hifu"]["output"] = {"backend": "modbus", "hostt": "127.0.0.1"}
    d["focus"]["driver"] = {"backend": "uart", "port": "/dev/ttyUSB0", "baud": 9600}
    d["imaging"]["planes"][1]["source"] = {"backend": "replay", "path": "x.mha", "pase": "fast"}
    assert sorted(_problems(d)) == [
        "focus.driver.baud: unknown key (misspelled?)",
        "hifu.output.hostt: unknown key (misspelled?)",
        "imaging.planes[1].source.pase: unknown key (misspelled?)",
        "motion.axes[0].drive.bogus: unknown key (misspelled?)",
    ]


def test_a_section_named_like_a_backend_keeps_its_name_in_the_path():
    d = _default()
    d["sim"]["seedd"] = 3  # [sim] is a section; "sim" is also every device's simulated backend
    d["motion"]["axes"][0]["drive"]["speed"] = 1.0  # under the sim backend of an axis
    assert sorted(_problems(d)) == [
        "motion.axes[0].drive.speed: unknown key (misspelled?)",
        "sim.seedd: unknown key (misspelled?)",
    ]


def test_the_unions_and_the_registry_are_one_table():
    from drivers import registry
    from niuts_daemon.config import BACKEND_TAGS

    for key, kind in (("source", "frames"), ("drive", "axis"), ("output", "power"), ("driver", "focus")):
        names = {r.name for r in registry.registrations(kind)}
        assert BACKEND_TAGS[key] == names
        for name in names:
            cls = registry.backend_class(kind, name)  # every registration names a class that exists
            assert cls.__name__ in [r.target.rpartition(":")[2] for r in registry.registrations(kind)]
    with pytest.raises(LookupError, match="no axis backend named 'ethercat' \\(known: cia402, scl, sim\\)"):
        registry.backend_class("axis", "ethercat")


def test_composing_the_config_loads_no_vendor_library():
    code = (
        "import sys; import niuts_daemon.config as c; c.load_config(None); "
        "bad = [m for m in ('can', 'canopen', 'serial', 'pymodbus', 'pyigtl', 'cv2') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
