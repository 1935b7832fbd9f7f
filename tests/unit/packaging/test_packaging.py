"""What the treatment PC installs: the wheel carries every data file of the packages, the
lock pins every runtime dependency with hashes within pyproject's ranges, install.sh installs
that lock, and the README's SOUP list is the lock. (`.ci/install_check` installs and runs it.)"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
import zipfile

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tests.paths import REPO

PACKAGES = ("niuts_daemon", "drivers", "safety", "simroom")
IGNORED = (".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".hypothesis", ".pytest_cache", "recordings")


def _lock() -> dict[str, tuple[str, list[str]]]:
    """name -> (version, hashes) from requirements.lock."""
    text = (REPO / "requirements.lock").read_text()
    out = {}
    for block in re.split(r"\n(?=[A-Za-z0-9])", text):
        m = re.match(r"([A-Za-z0-9_.-]+)==(\S+)", block)
        if m:
            out[canonicalize_name(m[1])] = (m[2], re.findall(r"--hash=sha256:([0-9a-f]{64})", block))
    return out


def _runtime_requirements() -> list[Requirement]:
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    return [Requirement(r) for r in meta["project"]["dependencies"]]


def test_the_lock_pins_every_runtime_dependency_with_hashes_within_its_range():
    lock = _lock()
    assert lock, "requirements.lock pins nothing"
    for req in _runtime_requirements():
        name = canonicalize_name(req.name)
        assert name in lock, f"requirements.lock does not pin {req.name}"
        version, hashes = lock[name]
        assert req.specifier.contains(version, prereleases=True), f"{req.name}=={version} outside {req.specifier}"
    for name, (version, hashes) in lock.items():
        assert hashes, f"requirements.lock: {name}=={version} has no hash"


def test_install_sh_installs_the_lock_with_hashes_and_then_the_project_without_resolving():
    script = (REPO / "systemd" / "install.sh").read_text()
    lines = [ln for ln in script.splitlines() if "pip" in ln and " install " in ln and not ln.lstrip().startswith("#")]
    assert any("--require-hashes" in ln and "requirements.lock" in ln for ln in lines), lines
    project = [ln for ln in lines if '"$SRC"' in ln]
    assert project and all("--no-deps" in ln for ln in project), project


def test_the_readme_soup_list_is_the_lock():
    readme = (REPO / "README.md").read_text()
    sec = readme.split("The runtime dependencies (SOUP, IEC 62304), as locked:", 1)
    assert len(sec) == 2, "README.md has no SOUP list"
    rows = re.findall(r"^\| ([A-Za-z0-9_.-]+) \| ([^ |]+) \|", sec[1].split("\n## ", 1)[0], flags=re.M)
    listed = {canonicalize_name(n): v for n, v in rows if n not in ("package", "---")}
    assert listed == {n: v for n, (v, _) in _lock().items()}


@pytest.mark.timeout(300)
def test_the_wheel_carries_every_data_file_of_the_packages(tmp_path):
    tracked = subprocess.run(
        ["git", "ls-files", *PACKAGES], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    data = {p for p in tracked if not p.endswith(".py")}
    assert "drivers/motion/niuts_cia402.eds" in data  # the file the CANopen driver loads
    src = tmp_path / "src"  # a clean copy: setuptools' build/ in the tree keeps files that are gone
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(*IGNORED))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", str(tmp_path), str(src)],
        check=True,
        capture_output=True,
    )
    (whl,) = tmp_path.glob("niuts-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    missing = sorted(data - names)
    assert not missing, f"{whl.name} lacks {missing}"
    py = {p for p in tracked if p.endswith(".py")}
    assert not sorted(py - names), f"{whl.name} lacks modules {sorted(py - names)}"
