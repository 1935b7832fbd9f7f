"""When a late cycle or a late frame is a latched fault, and when it only withholds power.

A cycle over its budget, or no frame within the stale limit, means the power the cycle would
write is not backed by a fresh, timely look at the target: power must go off at once, and it
does, either way. Whether it must also *latch* (DISARMED until the operator acknowledges and
fires again) is a different question. A controller that shares its machine (the simulated
room, a loaded CI runner) is descheduled now and then for tens of milliseconds; latching each
of those stops the treatment for seconds each time, while nothing about the patient, the
robot or the HIFU is wrong. A *pattern* of lateness is another matter: it says the machine
cannot keep up, and then latching is right.

:class:`LateTolerance` (``service.late_tolerance = N``, ``service.late_window_s = W``): up to N
late events within any W seconds only withhold power (off now through the trip line, and the
verdict's own conditions, ``last_deadline_met`` and ``frames_fresh``, keep it off until a cycle
is on time again); the (N+1)-th within W latches the fault as before. N = 0, the default,
latches every one, exactly as before.

Pure: the caller passes the time in.
"""

from __future__ import annotations

import collections
import math


class LateTolerance:
    """Counts late events in a sliding window and says which ones latch."""

    def __init__(self, tolerance: int = 0, window_s: float = 10.0):
        if tolerance < 0 or not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"bad late tolerance: {tolerance!r} events within {window_s!r} s")
        self.tolerance = tolerance
        self.window_s = window_s
        self._events: collections.deque[float] = collections.deque()
        self.withheld = 0  # late events that only withheld power, since start

    def latches(self, now: float) -> bool:
        """Record a late event at ``now``: True when it must latch a fault, False when it
        only withholds power (it is within the tolerance of the window)."""
        while self._events and now - self._events[0] > self.window_s:
            self._events.popleft()
        self._events.append(now)
        if len(self._events) > self.tolerance:
            return True
        self.withheld += 1
        return False


__all__ = ["LateTolerance"]
