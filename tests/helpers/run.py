"""Run a Service in a test: start it, let ``during`` act once it is cycling, return its exit code."""

from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path


async def run_service(svc, seconds: float, during=None) -> int:
    """Run ``svc`` for ``seconds`` after start-up; ``during(svc)`` runs once it is cycling."""
    task = asyncio.create_task(svc.run(duration=seconds))
    if during is not None:
        t0 = time.monotonic()
        while svc.cycle.latest is None:
            assert not task.done() and time.monotonic() - t0 < 60, "service did not start cycling"
            await asyncio.sleep(0.05)
        await during(svc)
    return await task


async def run_ctl(sock: Path, *args: str) -> tuple[int, str, str]:
    """``niuts ctl --socket SOCK ARGS...`` as a separate process: (exit status, stdout, stderr)."""
    p = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "niuts_daemon.cli",
        "ctl",
        "--socket",
        str(sock),
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await p.communicate()
    return p.returncode if p.returncode is not None else -1, out.decode(), err.decode()
