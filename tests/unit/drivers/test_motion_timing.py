"""The motion drivers' liveness timings (issue 14): the defaults, and what is refused."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from drivers.motion.config import CanBusConfig, Cia402AxisBackend, SclAxisBackend
from drivers.motion.scl import REPLY_ACK, REPLY_HEX4, REPLY_INT, reply_timeout_s

BUS = {"interface": "virtual", "channel": "x"}


def test_the_defaults_are_10_ms_heartbeats_with_25_and_30_ms_consumers():
    bus = CanBusConfig(**BUS)
    assert (bus.master_heartbeat_ms, bus.master_heartbeat_consumer_ms) == (10.0, 30)
    drive = Cia402AxisBackend(bus=BUS, node_id=2, counts_per_unit=1.0)
    assert (drive.heartbeat_ms, drive.max_heartbeat_age_ms) == (10, 25.0)


def test_a_consumer_time_under_two_producer_periods_is_refused_with_the_reason():
    with pytest.raises(ValidationError, match="master_heartbeat_consumer_ms = 15 is less than two master_heartbeat_ms"):
        CanBusConfig(**BUS, master_heartbeat_consumer_ms=15)
    with pytest.raises(ValidationError, match="max_heartbeat_age_ms = 19 is less than two heartbeat_ms periods"):
        Cia402AxisBackend(bus=BUS, node_id=2, counts_per_unit=1.0, max_heartbeat_age_ms=19.0)
    assert Cia402AxisBackend(bus=BUS, node_id=2, counts_per_unit=1.0, heartbeat_ms=20, max_heartbeat_age_ms=40.0)


def test_scl_timeouts_come_from_the_baud_rate_unless_set():
    assert SclAxisBackend(port="/dev/ttyS0").reply_timeout_ms is None
    assert SclAxisBackend(port="/dev/ttyS0", reply_timeout_ms=50.0).reply_timeout_ms == 50.0
    # each character is 10 bits (8N1); a faster line gives a shorter timeout, a longer reply a longer one
    assert reply_timeout_s(19200, "IE", REPLY_INT) < reply_timeout_s(9600, "IE", REPLY_INT)
    assert (
        reply_timeout_s(9600, "MD", REPLY_ACK)
        < reply_timeout_s(9600, "SC", REPLY_HEX4)
        < reply_timeout_s(9600, "IE", REPLY_INT)
    )
    assert reply_timeout_s(9600, "MD", REPLY_ACK) == pytest.approx((3 + 4) * 10 / 9600 + 0.003)
