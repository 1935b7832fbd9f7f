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
