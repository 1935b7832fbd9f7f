"""Paths the tests share: the repository root and its default configuration."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "config.toml"
