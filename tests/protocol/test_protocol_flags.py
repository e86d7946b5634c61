"""protocol.flags: the phase manager's bits, readable without importing onboard."""

from __future__ import annotations

import pytest

from protocol.flags import Flag, condition_bits, waypoint_index, with_waypoint


def test_values_are_the_phase_managers() -> None:
    assert {f.name: f.value for f in Flag} == {
        "ON_CIRCLE": 1, "PATTERN": 2, "READY": 4, "SYNCED": 8,
        "FORMED": 16, "COMPLETE": 32, "ALONE": 64, "HOLD": 128,
    }  # fmt: skip


def test_waypoint_index_in_bits_8_to_15() -> None:
    flags = Flag.ON_CIRCLE | Flag.FORMED | (7 << 8)
    assert waypoint_index(flags) == 7
    assert condition_bits(flags) == Flag.ON_CIRCLE | Flag.FORMED
    assert waypoint_index(0xFFFF) == 255
    assert with_waypoint(flags, 3) == Flag.ON_CIRCLE | Flag.FORMED | (3 << 8)
    with pytest.raises(ValueError):
        with_waypoint(0, 256)
