"""The log limiter: one line per reason per period, the rest counted and reported on the next."""

from __future__ import annotations

import pytest

from protocol.ratelimit import MAX_REASONS, LogLimiter, suffix


def test_one_line_per_reason_per_period_with_the_count_held_back() -> None:
    lim = LogLimiter(5.0)
    admitted = [t for t in range(0, 1000) if lim.admit("auth", t * 0.01) is not None]  # 100 Hz for 10 s
    assert admitted == [0, 500]  # at 0 s and at 5 s
    assert lim.held("auth") == 499 and lim.total("auth") == 1000
    assert lim.admit("auth", 10.0) == 499  # the line at 10 s says how many it stood for
    assert lim.admit("decode", 10.0) == 0  # another reason has its own budget
    assert lim.admit("decode", 14.99) is None and lim.admit("decode", 15.0) == 1


def test_reasons_are_bounded() -> None:
    lim = LogLimiter(1.0)
    for i in range(MAX_REASONS + 100):  # a caller that puts the attacker's key in the reason
        lim.admit(f"key {i}", 0.0)
    assert len(lim._last) == MAX_REASONS + 1  # the first 64, then one shared slot


def test_suffix_and_bad_period() -> None:
    assert suffix(0) == "" and suffix(3) == " (3 more since the last such line)"
    with pytest.raises(ValueError):
        LogLimiter(0.0)
