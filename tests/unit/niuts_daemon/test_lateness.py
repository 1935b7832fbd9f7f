"""Which late cycles and frames latch a fault, and which only withhold power."""

from __future__ import annotations

import math

import pytest

from niuts_daemon.lateness import LateTolerance


def test_zero_tolerance_latches_every_late_event_as_before():
    lt = LateTolerance(0, 10.0)
    assert all(lt.latches(t) for t in (0.0, 0.1, 50.0))
    assert lt.withheld == 0


def test_up_to_n_within_the_window_only_withhold_the_next_latches():
    lt = LateTolerance(2, 10.0)
    assert not lt.latches(0.0) and not lt.latches(4.0)
    assert lt.latches(9.0)  # the third within 10 s: the machine cannot keep up
    assert lt.withheld == 2


def test_events_leave_the_window():
    lt = LateTolerance(1, 10.0)
    assert not lt.latches(0.0)
    assert not lt.latches(10.5)  # the first is out of the window
    assert lt.latches(11.0)
    assert not lt.latches(40.0)


@pytest.mark.parametrize("n,w", [(-1, 10.0), (1, 0.0), (1, math.nan), (1, math.inf)])
def test_bad_settings_are_refused(n, w):
    with pytest.raises(ValueError, match="bad late tolerance"):
        LateTolerance(n, w)
