"""The room's wire codec and the respiratory motion model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.roomlink.wire import Decoder, WireError, encode_frame, encode_json
from simroom.patient import Breathing, BreathingParams


def test_frames_and_json_round_trip_in_arbitrary_chunks():
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    data = encode_json(b"S", {"t": 1.5}) + encode_frame(1, 7, 2.25, img, (1.0, 2.0, 3.0)) + encode_json(b"R", {"id": 3})
    for cut in range(1, len(data)):
        d = Decoder()
        msgs = d.feed(data[:cut]) + d.feed(data[cut:])
        assert [k for k, _ in msgs] == ["S", "F", "R"]
        f = msgs[1][1]
        assert (f.plane, f.seq, f.t_capture, f.truth_mm) == (1, 7, 2.25, (1.0, 2.0, 3.0))
        np.testing.assert_array_equal(f.image, img)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_raises_wire_error_or_waits_never_anything_else(blob):
    d = Decoder()
    try:
        d.feed(blob)
    except WireError:
        pass


def test_truncated_pixels_are_named():
    img = np.zeros((4, 4), np.uint8)
    data = bytearray(encode_frame(0, 9, 0.0, img, (0, 0, 0)))
    data[3] -= 2  # claim two bytes fewer
    with pytest.raises(WireError, match="frame 9"):
        Decoder().feed(bytes(data[:-2]))


def test_breathing_is_continuous_quasi_periodic_and_within_amplitude():
    b = Breathing(BreathingParams((15.0, 3.0, 6.0), 4.0, 2, 0.1, seed=3))
    t = np.arange(0, 60, 1 / 30)
    d = np.array([b.displacement(x) for x in t])
    assert np.allclose(d[0], b.displacement(0.0)) and np.linalg.norm(d[0]) < 1e-9
    step = np.abs(np.diff(d, axis=0)).max()
    assert step < 0.6  # mm per frame: no jumps at breath boundaries
    pp = np.ptp(d[:, 0])
    assert 10.0 < pp < 25.0
    # dominant frequency near 1 / period
    spec = np.abs(np.fft.rfft(d[:, 0] - d[:, 0].mean()))
    f = np.fft.rfftfreq(len(t), 1 / 30)[spec.argmax()]
    assert 0.18 < f < 0.33
    assert b.displacement(17.3) is not None and np.allclose(b.displacement(17.3), b.displacement(17.3))
