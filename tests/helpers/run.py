"""Run a Service in a test: start it, let ``during`` act once it is cycling, return its exit code."""

from __future__ import annotations

import asyncio
import time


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
