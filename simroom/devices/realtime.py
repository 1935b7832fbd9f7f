"""Real-time scheduling for the simulated devices' threads, where the machine allows it.

A simulated device stands for dedicated hardware: a servo drive sends its CANopen heartbeat
from its own firmware every 10 ms to within a fraction of a millisecond, an SCL drive answers
within its command loop. As Python threads at normal scheduling on a loaded 2-core machine they
wait for a CPU instead (a 10 ms heartbeat thread, measured here at a load of 8: gaps up to
58 ms; at SCHED_FIFO 20: up to 14 ms), and that wait would be counted as the daemon's, or fault
it. :func:`raise_threads` puts the named threads at SCHED_FIFO ``priority`` (the benchmark's
``--devices-fifo``, the way ``--module-fifo`` does it for the output module's process); where
that is refused (no CAP_SYS_NICE, no RLIMIT_RTPRIO) the threads run as they are, and the result
says so.
"""

from __future__ import annotations

import os
import threading

#: the threads of the simulated CANopen drives and SCL drive: their own loops, the python-can
#: cyclic sender of each heartbeat, and the notifier of each python-can bus (the drives' ears)
DEVICE_THREADS = ("sim-cia402", "sim-scl", "Cyclic send task", "Notifier for bus")


def raise_threads(priority: int, prefixes: tuple[str, ...] = DEVICE_THREADS) -> dict[str, str]:
    """Every live thread whose name starts with one of ``prefixes``: SCHED_FIFO ``priority``
    (0: nothing changes). What each got, by thread name ("fifo N", or why it was refused)."""
    got: dict[str, str] = {}
    if priority <= 0:
        return got
    for t in threading.enumerate():
        if t.native_id is None or not t.name.startswith(prefixes):
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(priority))
            got[t.name] = f"fifo {priority}"
        except OSError as exc:
            got[t.name] = f"refused: {exc}"
    return got
