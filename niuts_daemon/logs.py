"""structlog, configured once: JSON lines for the journal, readable console on a terminal."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable

import structlog

#: called (from whichever thread logged) when the log stream fails (disk full, EIO, EPIPE),
#: once per failure episode; the service latches the fault ``record_failed`` with it
on_failure: Callable[[str], None] | None = None


class SafeStream:
    """A log stream whose write and flush never raise: a full disk under the journal's file,
    or a closed pipe, must not take STOP, a fault latch or a signal handler down with it."""

    def __init__(self, stream):
        self.stream = stream
        self.failed: str | None = None
        self.lost = 0

    def write(self, text: str) -> int:
        """Write, or count the line as lost."""
        try:
            n = self.stream.write(text)
        except (OSError, ValueError) as exc:
            self._fail(exc)
            return len(text)
        self.failed = None
        return n

    def flush(self) -> None:
        """Flush, or count the failure."""
        try:
            self.stream.flush()
        except (OSError, ValueError) as exc:
            self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        self.lost += 1
        first = self.failed is None
        self.failed = repr(exc)
        hook = on_failure
        if first and hook is not None:
            try:
                hook(f"log stream: {exc!r}")
            except Exception:
                pass

    def isatty(self) -> bool:
        """As the stream it wraps."""
        try:
            return self.stream.isatty()
        except (OSError, ValueError, AttributeError):
            return False


_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def configure(fmt: str = "auto", level: str = "info", stream=None) -> None:
    """Configure structlog for the process. ``fmt`` is auto, json or console."""
    stream = stream or sys.stderr
    console = fmt == "console" or (fmt == "auto" and hasattr(stream, "isatty") and stream.isatty())
    processors: list[structlog.typing.Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]
    if console:
        processors.append(structlog.dev.ConsoleRenderer(colors=False))
    else:
        processors += [structlog.processors.dict_tracebacks, structlog.processors.JSONRenderer()]
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        # structlog's stub asks for a TextIO, but PrintLogger only calls write and flush
        logger_factory=structlog.PrintLoggerFactory(file=SafeStream(stream)),  # type: ignore[arg-type]
        cache_logger_on_first_use=False,
    )
