"""protocol.epochs: the epoch rule the peer link, the phase manager and the commander share."""

from __future__ import annotations

from protocol.epochs import command_of_phase, fresh_epoch, supersedes
from protocol.messages import CommandCode


def test_only_a_later_epoch_supersedes() -> None:
    assert supersedes(3, 2) and not supersedes(2, 2) and not supersedes(1, 2)


def test_a_peer_past_phase_1_followed_a_go() -> None:
    assert [command_of_phase(p) for p in range(5)] == [CommandCode.ABORT] * 2 + [CommandCode.GO] * 3


def test_fresh_epoch_is_one_above_all_seen() -> None:
    assert (fresh_epoch(), fresh_epoch(0), fresh_epoch(4, 7, 2)) == (1, 1, 8)
