"""Real-time threads stay real-time: the threads that guard the loop run at SCHED_FIFO above it.

Under systemd the daemon runs at SCHED_FIFO 50 with ``CPUSchedulingResetOnFork=yes``, which
keeps spawned workers (the template builder, the simulated room) from inheriting a real-time
slot. But reset-on-fork applies to every ``clone``, threads included: the cycle watchdog and the
CAN listener (python-can's notifier) would run at SCHED_OTHER, *below* the loop they guard
(reproduced with ``chrt -f -R``). :func:`raise_threads` gives each an explicit SCHED_FIFO
priority ``above`` the loop's (within ``LimitRTPRIO``), with reset-on-fork kept. Where the loop
itself is not real-time (a terminal, the tests), nothing changes.
"""

from __future__ import annotations

import os
import sys
import threading
from concurrent.futures import Future

import structlog

log = structlog.get_logger("rt")

#: the threads that guard the loop: the cycle watchdog, the CAN listener (python-can's notifier,
#: whose thread python-can 4 names 'Notifier for bus "CHANNEL"'; "can.notifier" before that)
GUARD_THREADS = ("cycle-watchdog", "Notifier for bus", "can.notifier")


def policy_of(tid: int) -> tuple[str, int]:
    """(policy name, priority) of a thread (a native thread id) or process."""
    pol = os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    name = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}.get(pol, str(pol))
    return name, os.sched_getparam(tid).sched_priority


def raise_threads(prefixes: tuple[str, ...] = GUARD_THREADS, above: int = 5) -> dict[str, str]:
    """Every live thread whose name starts with one of ``prefixes``: SCHED_FIFO at the loop's
    (this, the main, thread's) priority + ``above``, reset-on-fork kept. What each got, by name."""
    main_pol, main_prio = policy_of(0)
    if main_pol not in ("fifo", "rr"):
        return {}
    prio = min(main_prio + above, os.sched_get_priority_max(os.SCHED_FIFO))
    flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    got = {}
    for t in threading.enumerate():
        if t.native_id is None or not t.name.startswith(prefixes):
            continue
        try:
            os.sched_setscheduler(t.native_id, flags, os.sched_param(prio))
            got[t.name] = f"fifo {prio}"
        except OSError as exc:  # no LimitRTPRIO for it: say so, the thread runs as it is
            got[t.name] = f"refused: {exc}"
            log.error("rt_thread_refused", thread=t.name, priority=prio, error=str(exc))
    log.info("rt_threads", loop=f"{main_pol} {main_prio}", threads=got)
    return got


#: how long a thread that wants the interpreter lock waits for the one that holds it, at most, s
SWITCH_INTERVAL_S = 0.001


def short_switch_interval() -> float:
    """The off paths that run in threads (the cycle watchdog, the CAN listener's EMCY, the STOP
    socket) need the interpreter lock for a few microseconds when they act; Python makes them
    wait for the thread that holds it up to ``sys.getswitchinterval()``, 5 ms by default, which
    is the whole budget of a STOP (``bench/safety.py`` measured its tail at 5.5 ms). 1 ms bounds
    that wait; the cycle loses nothing when no other thread wants the lock. Returns the old value."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return old


def opencv_on_the_loop_thread() -> int:
    """OpenCV's work in the cycle on the calling thread alone (``cv2.setNumThreads(1)``);
    returns the former thread count.

    The cycle's OpenCV calls are small (a 64 px template, a +-40 px window, the ECC refinement
    of one match): split over worker threads they cost more (the refinement 0.40 ms with two
    threads, 0.31 ms with one, on this 2-core machine). And under systemd the workers are
    started with reset-on-fork, at normal scheduling below the SCHED_FIFO loop that waits for
    them: on a busy machine the loop would wait for threads that wait for a CPU. (The template
    build runs in a process of its own, with OpenCV's own default.)"""
    import cv2

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    return old


def in_thread(name: str, fn, *args) -> Future:
    """``fn(*args)`` in a thread of its own, named ``name``, its result or exception in the
    returned future (``asyncio.wrap_future`` awaits it); the thread ends with it. For one-off
    work off the event loop (a planning-scan check, reading a planning scan) without a pool
    whose idle threads outlive it."""
    fut: Future = Future()

    def work() -> None:
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - handed to whoever reads the future
            fut.set_exception(exc)

    threading.Thread(target=work, name=name, daemon=True).start()
    return fut
