"""Frame-stream health: every source's frames pass through :class:`FrameHealth`.

Detected per frame (so within one frame period of the cause): a frozen stream (a frame
identical to the previous one: live ultrasound always has noise), a black frame (lost
acoustic contact, a dead link), a saturated frame, a change of size or pixel format, and
capture timestamps going backwards. A stall (no frame at all within ``stale_frame_periods``)
is detected by the cycle's bounded wait. Each fault is logged once when it starts and a
recovery when a good frame follows; the caller turns a fault into a latched safety fault.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import structlog

from drivers.base import Frame, FrameSource
from drivers.errors import FrameError

log = structlog.get_logger("frames")


@dataclass(frozen=True)
class HealthParams:
    """Thresholds (grey levels 0..255)."""

    black_max_mean: float = 4.0  # a frame darker than this on average is black
    saturated_fraction: float = 0.5  # more than this fraction of pixels at 255 is saturated


class FrameHealth:
    """Checks one source's frames; pure apart from logging."""

    def __init__(self, source: str, params: HealthParams = HealthParams()):
        self.source = source
        self.p = params
        self._prev: Frame | None = None
        self._shape: tuple[int, ...] | None = None
        self._dtype: np.dtype | None = None
        self.active: str | None = None  # the fault in force, if any

    def check(self, f: Frame) -> str | None:
        """The fault kind this frame shows, or None. Updates the recovery state."""
        kind, why = self._classify(f)
        if kind is not None and kind != self.active:
            log.error("frame_fault", source=self.source, fault=kind, seq=f.seq, detail=why)
        elif kind is None and self.active is not None:
            log.warning("frame_recovered", source=self.source, fault=self.active, seq=f.seq)
        self.active = kind
        self._last_why = why
        if kind not in ("frame_size_change", "frame_format_change"):
            self._prev = f
        return kind

    @property
    def detail(self) -> str:
        """Why the last frame failed its check (empty when it passed)."""
        return getattr(self, "_last_why", "")

    def _classify(self, f: Frame) -> tuple[str | None, str]:
        img = f.image
        if self._shape is None:
            self._shape, self._dtype = img.shape, img.dtype
        if img.dtype != self._dtype or img.ndim != 2:
            return "frame_format_change", f"pixel format {img.dtype}/{img.ndim}-D, expected {self._dtype}/2-D"
        if img.shape != self._shape:
            return (
                "frame_size_change",
                f"size {img.shape[1]}x{img.shape[0]}, expected {self._shape[1]}x{self._shape[0]}",
            )
        prev = self._prev
        if prev is not None and f.t_capture < prev.t_capture:
            return "frame_time_backwards", f"capture time {f.t_capture:.6f} < previous {prev.t_capture:.6f}"
        mean = float(img.mean())
        if mean <= self.p.black_max_mean:
            return "black_frame", f"mean grey {mean:.1f}"
        sat = float(np.count_nonzero(img == 255)) / img.size
        if sat > self.p.saturated_fraction:
            return "saturated_frame", f"{sat * 100:.0f} % of pixels saturated"
        if prev is not None and prev.image.shape == img.shape and np.array_equal(prev.image, img):
            return "frozen_stream", f"frame {f.seq} identical to frame {prev.seq}"
        return None, ""


class MonitoredSource:
    """Wraps any FrameSource: its frames pass the health checks, faults raise FrameError."""

    def __init__(self, inner: FrameSource, params: HealthParams = HealthParams()):
        self.inner = inner
        self.name = inner.name
        self.health = FrameHealth(inner.name, params)

    def __getattr__(self, item):
        return getattr(self.inner, item)

    @property
    def state(self):
        """The wrapped source's lifecycle state."""
        return self.inner.state

    @property
    def dropped(self) -> int:
        """Frames the wrapped source dropped."""
        return self.inner.dropped

    async def next_frame(self) -> Frame:
        """The wrapped source's next frame, checked (FrameError naming the failed check)."""
        f = await self.inner.next_frame()
        kind = self.health.check(f)
        if kind is not None:
            raise FrameError(f.source, self.health.detail, f.seq, kind=kind)
        return f

    async def connect(self) -> None:
        """Connect the wrapped source."""
        await self.inner.connect()

    async def activate(self) -> None:
        """Activate the wrapped source."""
        await self.inner.activate()

    async def deactivate(self) -> None:
        """Deactivate the wrapped source."""
        await self.inner.deactivate()

    async def close(self) -> None:
        """Close the wrapped source."""
        await self.inner.close()
