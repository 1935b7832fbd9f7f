"""Shared fixtures. Every test fails if it leaves a thread or an asyncio task running."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from niuts_daemon import logs


@pytest.fixture(autouse=True)
def _configure_logging():
    logs.configure("json", "warning")


@pytest.fixture(autouse=True)
def _no_leaked_threads():
    before = {t.ident for t in threading.enumerate()}
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked, f"test leaked threads: {[t.name for t in leaked]}"


@pytest.fixture(autouse=True)
async def _no_leaked_tasks():
    yield
    me = asyncio.current_task()
    for _ in range(50):
        others = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
        if not others:
            break
        await asyncio.sleep(0.02)
    assert not others, f"test leaked tasks: {[t.get_name() for t in others]}"
