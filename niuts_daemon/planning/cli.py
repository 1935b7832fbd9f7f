"""``niuts segment`` and ``niuts plan make|evaluate`` (registered by :mod:`niuts_daemon.volume.cli`)."""

from __future__ import annotations


def add_parsers(sub) -> None:
    """Register ``segment`` and ``plan`` on the ``niuts`` subcommands."""
