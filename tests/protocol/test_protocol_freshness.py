"""Receiver/Freshness: replayed, stale, future, foreign, forged messages refused and counted."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    REASONS,
    AgentState,
    CodecError,
    CommandCode,
    FreshnessConfig,
    OperatorCommand,
    Receiver,
)

KEY = b"k" * 32
NOW = 1_700_000_000_000


def state(sysid: int = 2, seq: int = 1, t: int = NOW, epoch: int = 0) -> bytes:
    return AgentState(sysid, seq, t, 0, 0, 0, 0, 0, 0, 1, epoch).encode(KEY)


def reason(rx: Receiver, data: bytes, now: int = NOW) -> str:
    try:
        rx.accept(data, now)
    except CodecError as e:
        return e.reason
    return "accepted"


def test_each_refusal_counted_under_its_reason() -> None:
    rx = Receiver(KEY, team={1, 2, 3})
    assert reason(rx, state(seq=1)) == "accepted"
    assert reason(rx, state(seq=1)) == "replay"  # the very same bytes again
    assert reason(rx, b"\x00garbage") == "decode"
    assert reason(rx, AgentState(2, 5, NOW, 0, 0, 0, 0, 0, 0, 1).encode(b"z" * 32)) == "auth"
    assert reason(rx, state(sysid=9, seq=2)) == "foreign"
    assert reason(rx, state(seq=3, t=NOW + 5_000)) == "future"
    assert reason(rx, state(seq=4, t=NOW - 5_000)) == "stale"
    assert rx.rejected() == {"decode": 1, "auth": 1, "foreign": 1, "future": 1, "stale": 1,
                             "replay": 1}  # fmt: skip
    assert set(rx.rejected()) == set(REASONS)
    assert rx.accepted == 1


def test_replay_later_is_refused() -> None:
    rx = Receiver(KEY)
    old = state(seq=10, t=NOW)
    assert reason(rx, old) == "accepted"
    assert reason(rx, state(seq=11, t=NOW + 100), NOW + 100) == "accepted"
    assert reason(rx, old, NOW + 200) == "replay"  # within the window: older than the last
    assert reason(rx, old, NOW + 2_000) == "stale"  # later on: too old anyway


def test_window_edges() -> None:
    rx = Receiver(KEY, freshness=FreshnessConfig(stale_ms=1000, future_ms=500))
    assert reason(rx, state(seq=1, t=NOW - 1000)) == "accepted"
    assert reason(rx, state(sysid=3, seq=1, t=NOW + 500)) == "accepted"
    assert reason(rx, state(sysid=4, seq=1, t=NOW - 1001)) == "stale"
    assert reason(rx, state(sysid=5, seq=1, t=NOW + 501)) == "future"


def test_restarted_sender_is_not_locked_out() -> None:
    """A daemon that restarts counts seq from 1 again; its clock has moved on: accepted."""
    rx = Receiver(KEY)
    assert reason(rx, state(seq=5000, t=NOW)) == "accepted"
    assert reason(rx, state(seq=1, t=NOW + 300), NOW + 300) == "accepted"
    assert reason(rx, state(seq=1, t=NOW + 300), NOW + 300) == "replay"
    # same millisecond: seq breaks the tie
    assert reason(rx, state(seq=2, t=NOW + 300), NOW + 300) == "accepted"


def test_refused_messages_do_not_move_the_mark() -> None:
    rx = Receiver(KEY)
    assert reason(rx, state(seq=1, t=NOW + 10_000)) == "future"  # a clock gone wrong...
    assert reason(rx, state(seq=2, t=NOW)) == "accepted"  # ...does not lock the sender out


def test_streams_are_per_sender_and_type() -> None:
    rx = Receiver(KEY)
    assert reason(rx, state(sysid=2, seq=7)) == "accepted"
    assert reason(rx, state(sysid=3, seq=7)) == "accepted"
    cmd = OperatorCommand(2, CommandCode.GO, 1, 7, NOW).encode(KEY)  # sender 2, same seq/time
    assert reason(rx, cmd) == "accepted"


def test_operators_filter_commands_team_filters_states() -> None:
    rx = Receiver(KEY, team={1, 2}, operators={255})
    assert reason(rx, OperatorCommand(254, CommandCode.GO, 1, 1, NOW).encode(KEY)) == "foreign"
    assert reason(rx, OperatorCommand(255, CommandCode.GO, 1, 1, NOW).encode(KEY)) == "accepted"
    assert reason(rx, state(sysid=255)) == "foreign"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 20), st.integers(-1500, 1500)), max_size=40))
def test_accepted_sequence_is_strictly_increasing(msgs: list[tuple[int, int]]) -> None:
    """Whatever order messages arrive in, what is accepted is strictly newer each time."""
    rx = Receiver(KEY)
    accepted: list[tuple[int, int]] = []
    for seq, dt in msgs:
        try:
            m = rx.accept(state(seq=seq, t=NOW + dt), NOW)
        except CodecError as e:
            assert e.reason in ("replay", "stale", "future")
        else:
            accepted.append((m.time_ms, m.seq))
    assert accepted == sorted(set(accepted))
