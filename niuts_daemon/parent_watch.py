"""A child process that ends with its parent, however the parent ends (SIGKILL included).

The service starts its live views (:mod:`niuts_daemon.streaming`, :mod:`niuts_daemon.web`) with
a pipe on their stdin whose write end only the service holds (close-on-exec: no other child
inherits it). When the service's process ends, the kernel closes that end and the view reads end
of file: it then stops as on SIGTERM. A killed daemon therefore leaves no view behind holding its
port and its board (a restarted daemon could not serve, and the operator would watch a frozen
picture of a session that is gone). No ``preexec_fn`` (``PR_SET_PDEATHSIG``): the service has
threads, and a parent-death signal follows the thread that forked, not the process.
"""

from __future__ import annotations

import os
import signal
import sys
import threading


def stop_at_end_of_stdin() -> threading.Thread:
    """Send this process SIGTERM when its stdin reaches end of file (the parent is gone)."""

    def run() -> None:
        try:
            while os.read(sys.stdin.fileno(), 4096):  # the parent writes nothing: this returns at EOF
                pass
        except (OSError, ValueError):  # stdin closed or not readable: as good as EOF
            pass
        os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=run, name="parent-watch", daemon=True)
    t.start()
    return t


__all__ = ["stop_at_end_of_stdin"]
