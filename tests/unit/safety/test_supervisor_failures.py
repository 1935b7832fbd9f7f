"""The mode machine never fails: a treatment record that raises on every write (a full disk,
an I/O error, a read-only filesystem) latches ``record_failed`` and raises nothing out of stop,
fault, acknowledge or tick; acknowledge leaves the mode DISARMED whatever happened before."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from safety.supervisor import Mode, Supervisor


class FlakyRecord:
    """A record whose writes fail when the test says so."""

    def __init__(self, failing: list[bool]):
        self.failing = failing
        self.k = 0

    def _maybe_fail(self, *a, **kw) -> None:
        fail = self.failing[self.k % len(self.failing)]
        self.k += 1
        if fail:
            raise OSError(28, "No space left on device")

    mode = fault = acknowledged = power = write = _maybe_fail


def test_a_stop_whose_record_write_fails_still_disarms_and_latches_record_failed():
    s = Supervisor(record=FlakyRecord([False]))
    s.arm(0.0)
    s.fire(0.1)
    assert s.mode is Mode.IRRADIATING
    s.record.failing = [True]
    s.stop(who="nurse")  # must not raise
    assert s.mode is Mode.DISARMED
    assert "record_failed" in s.faults and "No space left" in s.faults["record_failed"]
    ok, why = s.arm(0.2)
    assert not ok and "record_failed" in why


actions = st.lists(
    st.tuples(st.sampled_from(["arm", "fire", "stop", "fault", "ack", "tick"]), st.floats(0, 100)), max_size=30
)


@settings(max_examples=400, deadline=None)
@given(actions, st.lists(st.booleans(), min_size=1, max_size=8))
def test_acknowledge_never_leaves_any_mode_but_disarmed_whatever_failed(seq, failing):
    s = Supervisor(record=FlakyRecord(failing))
    for what, t in seq:
        if what == "arm":
            s.arm(t)
        elif what == "fire":
            s.fire(t)
        elif what == "stop":
            s.stop()
        elif what == "fault":
            s.fault("stale_frames", "test")
        elif what == "tick":
            s.tick(t)
        else:
            s.acknowledge()
            # only the acknowledgement's own record line failing may latch again
            assert s.mode is Mode.DISARMED and set(s.faults) <= {"record_failed"}
        if s.mode is Mode.IRRADIATING:
            assert not s.faults  # a latched fault always disarms, even when its record line failed
    s.acknowledge()
    assert s.mode is Mode.DISARMED
