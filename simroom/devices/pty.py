"""Pseudo-terminals for the simulators: a device path that pyserial (and python-can's slcan
interface) opens exactly like a USB-serial adapter, and the threads that serve it."""

from __future__ import annotations

import abc
import os
import select
import threading
import tty
from collections.abc import Callable, Iterator
from typing import Self


def open_pty() -> tuple[int, int, str]:
    """(master fd, slave fd, slave path); the slave is raw (no echo, no line discipline)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def close_fds(*fds: int) -> None:
    """Close every fd, ignoring those already closed."""
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


class PtyDevice(abc.ABC):
    """Base of a simulated device behind pseudo-terminals: its ptys, the daemon threads that
    serve them (:meth:`_workers`), ``start()`` and ``close()``. :attr:`path` is the first pty's
    device path, the one a driver opens."""

    def __init__(self, ptys: int = 1):
        self._ptys = [open_pty() for _ in range(ptys)]
        self._master, self._slave, self.path = self._ptys[0]
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=fn, name=name, daemon=True) for name, fn in self._workers()]

    @abc.abstractmethod
    def _workers(self) -> list[tuple[str, Callable[[], None]]]:
        """(thread name, function) of every serving thread: each device says its own."""

    def start(self) -> Self:
        """Start serving; returns the device."""
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        """Stop the threads (each polls every 50 ms) and close the ptys."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        close_fds(*(fd for master, slave, _ in self._ptys for fd in (master, slave)))

    def _chunks(self, fds: list[int] | None = None, skip_errors: bool = False) -> Iterator[tuple[int, bytes]]:
        """(fd, bytes) as they come on the masters ``fds`` (default the first), until close().
        A read error ends it, or (``skip_errors``: nobody has that pty open yet) is skipped."""
        fds = fds or [self._master]
        while not self._stop.is_set():
            readable, _, _ = select.select(fds, [], [], 0.05)
            for fd in readable:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    if skip_errors:
                        continue
                    return
                yield fd, data


class NullModem(PtyDevice):
    """Two ptys whose masters are joined by a thread: a serial cable with a device path at
    each end (``path_a``, ``path_b``), for two programs that each open a port by its path
    (the simulated Modbus RTU module and the daemon)."""

    def __init__(self):
        super().__init__(ptys=2)
        self.path_a, self.path_b = self._ptys[0][2], self._ptys[1][2]

    def _workers(self) -> list[tuple[str, Callable[[], None]]]:
        return [("null-modem", self._run)]

    def _run(self) -> None:
        ma, mb = self._ptys[0][0], self._ptys[1][0]
        peer = {ma: mb, mb: ma}
        for fd, data in self._chunks([ma, mb], skip_errors=True):  # no one at the other end: nothing to carry
            try:
                os.write(peer[fd], data)
            except OSError:
                pass
