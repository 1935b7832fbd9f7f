"""A fault-injection wrapper between a frame source and the daemon's health checks, for tests,
benchmarks and scripted faults: frames pass unchanged, or with the fault of :attr:`mode`:

* ``"noise"``: the anatomy is gone (loss of acoustic contact): speckle noise, not black;
* ``"shift"``: the image shifted by ``shift_mm`` along u (the target suddenly off the focus);
* ``"freeze"``: the previous image again (a frozen grabber);
* ``"withhold"``: no frame at all until the mode is cleared (a stalled stream).

:attr:`t_first` is when the first faulty frame was handed over, :attr:`t_last_ok` when the
last good one was.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np


class Injector:
    """Between a frame source and the daemon's health checks: hands frames over unchanged, or
    with the fault of ``mode``, and notes when the first faulty one was handed over."""

    def __init__(self, inner, shift_mm: float = 3.0):
        self.inner = inner
        self.shift_mm = shift_mm
        self.mode: str | None = None
        self.t_first: float | None = None
        self.t_last_ok: float | None = None
        self._prev = None
        self._rng = np.random.default_rng(0)
        self._resume = asyncio.Event()

    def __getattr__(self, item):
        return getattr(self.inner, item)

    def set(self, mode: str | None) -> None:
        """Set the fault injected from now on (None: none)."""
        self.mode, self.t_first = mode, None
        if mode is None:
            self._resume.set()
        else:
            self._resume.clear()

    async def next_frame(self):
        """The wrapped source's next frame, with the fault in force applied."""
        f = await self.inner.next_frame()
        mode = self.mode
        if mode == "withhold":
            await self._resume.wait()
            return await self.inner.next_frame()
        if mode is None or (
            mode == "freeze" and self._prev is None
        ):  # nothing to repeat yet: this one is the frozen image
            self._prev = f
            self.t_last_ok = time.monotonic()
            return f
        if mode == "noise":  # contact lost: speckle noise, no anatomy
            img = self._rng.integers(20, 90, f.image.shape, dtype=np.uint8)
        elif mode == "shift":  # the target 3 mm away from where the focus is
            img = np.roll(f.image, int(round(self.shift_mm / f.spacing_mm[0])), axis=1)
        elif mode == "freeze":
            img = self._prev.image
        else:
            raise ValueError(mode)
        img = np.ascontiguousarray(img)
        img.flags.writeable = False
        if self.t_first is None:
            self.t_first = time.monotonic()
        return dataclasses.replace(f, image=img)
