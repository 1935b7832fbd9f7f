"""The ``niuts`` command line run in-process (cheaper than a subprocess on a loaded machine)."""

from __future__ import annotations

import pytest


@pytest.fixture
def niuts(capsys):
    """Run ``niuts ARGS`` in this process (its main(), as the entry point does): returncode, stdout, stderr."""
    import types

    from niuts_daemon.cli import main

    def run(*args):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:  # argparse's own usage errors
            rc = exc.code if isinstance(exc.code, int) else 1
        out = capsys.readouterr()
        return types.SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)

    return run
