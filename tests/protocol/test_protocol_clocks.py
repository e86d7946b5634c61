"""Per-sender clock offsets (protocol.freshness.ClockOffset, Freshness with clocks): peers whose
clocks are seconds apart or drift are accepted with their true age; replays still are not."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import AgentState, CodecError, Receiver
from protocol.freshness import ClockConfig, ClockOffset, Freshness
from protocol.messages import MsgType

KEY = b"c" * 32
NOW = 1_700_000_000_000
STATE = int(MsgType.STATE)


def state(sysid: int, seq: int, t: float) -> bytes:
    return AgentState(sysid, seq, round(t), 0, 0, 0, 0, 0, 0, 1).encode(KEY)


def outcome(f: Freshness, sender: int, seq: int, t: float, now: float) -> str:
    try:
        f.check((STATE, sender), seq, round(t), round(now))
    except CodecError as e:
        return e.reason
    return "accepted"


def simulate(offset_ms: float, rate: float, jitter_ms: float, seconds: float = 60.0,
             seed: int = 1) -> tuple[Freshness, list[float], int]:
    """A sender at 10 Hz whose clock is ``offset + rate * ours``; delays 5 ms + U(0, jitter).

    Returns the receiver's Freshness, the age error of every accepted state (estimated age
    minus true delay, ms) and the number refused.
    """
    rng = np.random.default_rng(seed)
    f = Freshness(clocks=ClockConfig())
    errors: list[float] = []
    refused = 0
    for k in range(int(seconds * 10)):
        sent = NOW + 100.0 * k  # our clock at the send
        stamp = NOW + offset_ms + rate * (sent - NOW)
        delay = 5.0 + rng.uniform(0, jitter_ms)
        now = sent + delay
        if outcome(f, 2, k, stamp, now) != "accepted":
            refused += 1
            continue
        est = f.offset_ms(2)
        assert est is not None
        age = now - (round(stamp) - est)
        errors.append(age - delay)
    return f, errors, refused


@pytest.mark.parametrize("offset_ms", [3000.0, -3000.0, 9000.0, 250.0])
def test_fixed_offset_is_learnt_and_ages_are_true(offset_ms: float) -> None:
    f, errors, refused = simulate(offset_ms, 1.0, jitter_ms=20.0)
    assert refused == 0
    est = f.offset_ms(2)
    assert est is not None and abs(est - offset_ms) < 10.0  # minus the least delay (5 ms)
    # Age = delay beyond the least seen: within the jitter (20 ms) of the true delay, past the first window.
    assert max(abs(e) for e in errors[30:]) < 30.0


@pytest.mark.parametrize("rate", [1.01, 0.99])
def test_one_percent_drift_with_jitter_is_tracked(rate: float) -> None:
    """1 %: 10 ms per second, 600 ms over the minute: far beyond the jitter, yet every state
    is accepted and its age stays within 50 ms of its true delay."""
    f, errors, refused = simulate(2000.0, rate, jitter_ms=30.0)
    assert refused == 0
    assert max(abs(e) for e in errors[30:]) < 50.0
    est = f.offset_ms(2)
    drift_end = 2000.0 + (rate - 1.0) * 59_900.0
    assert est is not None and abs(est - drift_end) < 50.0


def test_envelope_outlier_decays_at_bounded_slew() -> None:
    c = ClockConfig(window_ms=2000, max_slew=0.05)
    est = ClockOffset(c, 0.0, 0.0)
    est.update(400.0, 100.0)  # one state that looked 400 ms fresher (our clock lagged)
    assert est.offset == 400.0
    for k in range(2, 40):
        est.update(0.0, 100.0 * k)
    # The outlier leaves the window at 2.2 s; then the estimate falls at 5 % (5 ms per 100 ms).
    assert est.offset == pytest.approx(400.0 - 0.05 * (3900 - 2100))
    for k in range(40, 130):
        est.update(0.0, 100.0 * k)
    assert est.offset == 0.0  # 8 s after, back on the envelope, not below it


def test_offset_beyond_limit_refused_and_counted() -> None:
    f = Freshness(clocks=ClockConfig(max_offset_ms=10_000))
    assert outcome(f, 2, 1, NOW + 12_000, NOW) == "future"
    assert outcome(f, 3, 1, NOW - 12_000, NOW) == "stale"
    assert f.clock_refusals() == {2: (1, 12_000.0), 3: (1, -12_000.0)}
    assert f.offsets() == {}  # refused states never start an estimate
    assert outcome(f, 2, 2, NOW + 9_000, NOW) == "accepted"


def test_replays_still_refused_and_cannot_drag_the_estimate() -> None:
    f = Freshness(clocks=ClockConfig())
    # A peer 3 s ahead, 10 Hz, for 5 s; a recorder keeps everything.
    sent = [(k, NOW + 3000 + 100 * k, NOW + 100 * k + 5) for k in range(50)]
    for seq, stamp, now in sent:
        assert outcome(f, 2, seq, stamp, now) == "accepted"
    est = f.offset_ms(2)
    now = NOW + 5000
    for seq, stamp, _ in sent[::-1]:  # replay all of it, newest first, right after
        assert outcome(f, 2, seq, stamp, now) in ("replay", "stale")
        assert f.offset_ms(2) == est
    assert outcome(f, 2, 49, NOW + 3000 + 4900, now) == "replay"  # the newest, replayed at once
    # A genuine state goes on being accepted with its true age.
    assert outcome(f, 2, 50, NOW + 3000 + 5000, now + 7) == "accepted"
    assert abs(f.offset_ms(2) - 2995.0) <= 2.0


def test_replay_at_first_contact_is_corrected_by_the_first_genuine_state() -> None:
    f = Freshness(clocks=ClockConfig())
    assert outcome(f, 2, 7, NOW - 8000, NOW) == "accepted"  # an 8-s-old recording, first heard
    assert f.offset_ms(2) == -8000
    assert outcome(f, 2, 90, NOW + 3, NOW + 10) == "accepted"  # the genuine peer, within warm-up
    assert f.offset_ms(2) == pytest.approx(-7.0)
    assert outcome(f, 2, 8, NOW - 7900, NOW + 100) == "stale"  # the rest of the recording


def test_established_estimate_refuses_a_jump_then_resyncs() -> None:
    c = ClockConfig(resync_ms=3000, window_ms=2000)
    f = Freshness(clocks=c)
    k = 0
    for k in range(40):  # 4 s at offset 0: past the warm-up
        assert outcome(f, 2, k, NOW + 100 * k, NOW + 100 * k + 5) == "accepted"
    refused = 0
    for j in range(1, 60):  # the sender's clock jumps 5 s ahead (its GPS got the time)
        t = NOW + 100 * (k + j)
        r = outcome(f, 2, k + j, t + 5000, t + 5)
        if r == "accepted":
            break
        assert r == "future"
        refused += 1
    assert refused == 30  # 3 s at 10 Hz, then the estimate restarts
    assert f.resyncs == 1 and abs(f.offset_ms(2) - 4995) < 1.0


def test_receiver_with_clocks_counts_and_other_types_use_the_estimate() -> None:
    from protocol import CommandCode, OperatorCommand

    rx = Receiver(KEY, clocks=ClockConfig())
    rx.accept(state(2, 1, NOW + 3000), NOW)  # agent 2 is 3 s ahead of us
    rx.accept(state(3, 1, NOW - 3000), NOW)  # agent 3 is 3 s behind
    # An operator stamps in one agent's clock: accepted if within the window of any.
    for seq, t in enumerate((NOW - 3000, NOW, NOW + 3000)):
        rx.accept(OperatorCommand(255, CommandCode.GO, 1, seq, t).encode(KEY), NOW)
    with pytest.raises(CodecError) as e:
        rx.accept(OperatorCommand(255, CommandCode.GO, 1, 9, NOW + 5000).encode(KEY), NOW)
    assert e.value.reason == "future"
    with pytest.raises(CodecError) as e:
        rx.accept(OperatorCommand(255, CommandCode.GO, 1, 9, NOW - 4500).encode(KEY), NOW)
    assert e.value.reason == "stale"
    assert rx.rejected()["future"] == 1 and rx.rejected()["stale"] == 1


def test_our_clock_catching_up_during_warm_up_costs_no_state() -> None:
    """At start-up our clock lagged 2.4 s (a MAVLink backlog), then caught up: the first
    estimate was 2.4 s too high; within the warm-up the next states restart it, none refused."""
    f = Freshness(clocks=ClockConfig())
    assert outcome(f, 2, 1, NOW + 3000, NOW - 2400) == "accepted"
    for k in range(2, 40):
        t = NOW + 100 * k
        assert outcome(f, 2, k, t + 3000, t + 5) == "accepted", k
    assert abs(f.offset_ms(2) - 2995) < 1.0 and f.resyncs == 0
