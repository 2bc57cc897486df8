"""A flood of rejected messages writes a line a second per key, not one per message."""

from __future__ import annotations

import logging

from platoon.deploy import transport
from platoon.deploy.transport import ThrottledLog


def test_one_line_a_period_per_key_with_the_count_held_back(caplog, monkeypatch):
    now = [100.0]
    monkeypatch.setattr(transport.time, "monotonic", lambda: now[0])
    throttled = ThrottledLog(period=1.0)
    with caplog.at_level(logging.WARNING, logger="platoon"):
        for _ in range(1000):
            throttled.warn("platoon/r/link/2/1", "bad link message")
            throttled.warn("platoon/r/plant/meas/1", "bad measurement")
        now[0] += 1.5
        throttled.warn("platoon/r/link/2/1", "bad link message")
        throttled.flush("rejected messages")  # what was held back since, said at the end
    lines = [record.getMessage() for record in caplog.records]
    assert lines == [
        "bad link message",
        "bad measurement",
        "bad link message (and 999 more on this key in the last 1.5 s)",
        "999 more rejected messages on platoon/r/plant/meas/1, not logged one by one",
    ]


def test_keys_beyond_the_limit_share_one_budget(caplog, monkeypatch):
    monkeypatch.setattr(transport.time, "monotonic", lambda: 5.0)
    throttled = ThrottledLog(period=1.0)
    with caplog.at_level(logging.WARNING, logger="platoon"):
        for index in range(ThrottledLog.MAX_KEYS + 500):  # a sender inventing keys
            throttled.warn(f"platoon/r/junk/{index}", "junk")
    assert len(caplog.records) == ThrottledLog.MAX_KEYS + 1  # one per key told apart, one for the rest
