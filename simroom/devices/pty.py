"""Pseudo-terminals for the simulators: a device path that pyserial (and python-can's slcan
interface) opens exactly like a USB-serial adapter."""

from __future__ import annotations

import os
import tty


def open_pty() -> tuple[int, int, str]:
    """(master fd, slave fd, slave path); the slave is raw (no echo, no line discipline)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def close_fds(*fds: int) -> None:
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


class NullModem:
    """Two ptys whose masters are joined by a thread: a serial cable with a device path at
    each end (``path_a``, ``path_b``), for two programs that each open a port by its path
    (the simulated Modbus RTU module and the daemon)."""

    def __init__(self):
        import threading

        self._ma, self._sa, self.path_a = open_pty()
        self._mb, self._sb, self.path_b = open_pty()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="null-modem", daemon=True)

    def start(self) -> NullModem:
        self._thread.start()
        return self

    def _run(self) -> None:
        import select

        peer = {self._ma: self._mb, self._mb: self._ma}
        while not self._stop.is_set():
            r, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:  # no one has the other end open (yet): nothing to carry
                    continue
                try:
                    os.write(peer[fd], data)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        close_fds(self._ma, self._sa, self._mb, self._sb)
