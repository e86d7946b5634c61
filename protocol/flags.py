"""The bits of :attr:`protocol.messages.AgentState.flags`, as the phase manager sets them.

The codec treats ``flags`` as opaque; the meaning lives here (rather than in
``onboard.agent.phases``) because the GCS may import only :mod:`protocol` and must still tell the
operator why an agent is not ready for ``go``. ``onboard.agent.phases`` imports them from here.

Low byte: one bit per condition (:class:`Flag`). High byte (bits 8-15): the index of the route
waypoint the team is flying to in phase 4 (:func:`waypoint_index`).
"""

from __future__ import annotations

from enum import IntFlag
from typing import Final

WP_SHIFT: Final[int] = 8
WP_MASK: Final[int] = 0xFF << WP_SHIFT


class Flag(IntFlag):
    """Condition bits of the published flags (the low byte)."""

    ON_CIRCLE = 1  # own |r - r0| within the radius tolerance
    PATTERN = 2  # the team's potential within epsilon of the pattern minimum U*
    READY = 4  # phase 1 criteria held for the dwell time: ready for `go`
    SYNCED = 8  # phase 2 criteria held
    FORMED = 16  # phase 3 formation held
    COMPLETE = 32  # the route is flown
    ALONE = 64  # no live peer
    HOLD = 128  # the daemon holds (failsafe): not commanding


def waypoint_index(flags: int) -> int:
    """The route waypoint index carried in bits 8-15 of ``flags``."""
    return (int(flags) & WP_MASK) >> WP_SHIFT


def condition_bits(flags: int) -> Flag:
    """Only the condition bits of ``flags`` (the waypoint index masked off)."""
    return Flag(int(flags) & 0xFF)


def with_waypoint(flags: int, index: int) -> int:
    """``flags`` with its waypoint index replaced by ``index`` (0..255)."""
    if not 0 <= index <= 0xFF:
        raise ValueError(f"waypoint index {index} outside 0..255")
    return (int(flags) & ~WP_MASK & 0xFFFF) | (index << WP_SHIFT)
