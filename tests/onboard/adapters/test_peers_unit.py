"""PeerLink's bookkeeping without a network: callbacks fed fake samples, a fake clock."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import FakePayload, FakeSample

from onboard.adapters.peers import PeerLink, PeerLinkConfig
from protocol import Ack, AckResult, AgentState, CommandCode, OperatorCommand, decode
from protocol.keyspace import alive_key, cmd_key, state_key

KEY = b"u" * 32
SW = "unit"
T0 = 1_700_000_000.0


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, data: bytes) -> None:
        self.sent.append(data)


class _Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> float:
        return self.t


def make_link(**cfg: object) -> tuple[PeerLink, _Clock, _Pub]:
    clock = _Clock()
    link = PeerLink(PeerLinkConfig(swarm=SW, sysid=1, team=frozenset({1, 2, 3}), **cfg), KEY,  # type: ignore[arg-type]
                    clock=clock)  # fmt: skip
    pub = _Pub()
    link._pub_state = link._pub_ack = link._pub_event = pub  # no session: capture the puts
    return link, clock, pub


def state(sysid: int, seq: int, t: float, epoch: int = 0, command: int = 0, phase: int = 1) -> bytes:
    return AgentState(sysid, seq, round(t * 1000), 0, 0, 0, 0, 0, 0, phase, epoch,
                      command).encode(KEY)  # fmt: skip


def feed_state(link: PeerLink, sysid: int, data: bytes, key_sysid: int | None = None) -> None:
    link._on_state(FakeSample(state_key(SW, key_sysid or sysid), FakePayload(data)))


def feed_cmd(link: PeerLink, cmd: OperatorCommand) -> None:
    link._on_command(FakeSample(cmd_key(SW), FakePayload(cmd.encode(KEY))))


def test_view_ages_and_staleness() -> None:
    """Ages are on each peer's clock brought to ours: 2 runs 0.2 s behind us, so its first
    state (stamped T0 - 0.2 on arrival at T0) is 0 s old, and one delayed 0.3 s more is 0.3 s."""
    link, clock, _ = make_link()
    feed_state(link, 2, state(2, 1, T0 - 0.2))
    feed_state(link, 3, state(3, 1, T0))
    assert link.clock_offsets() == {2: pytest.approx(-0.2), 3: pytest.approx(0.0)}
    v = link.view()
    assert set(v) == {2, 3} and v[2].age == pytest.approx(0.0) and v[3].age == pytest.approx(0)
    clock.t = T0 + 0.4
    feed_state(link, 2, state(2, 2, T0 - 0.2 + 0.1))  # sent at our T0 + 0.1, 0.3 s in transit
    assert link.view()[2].age == pytest.approx(0.3)
    clock.t = T0 + 1.05
    assert set(link.view()) == {2}  # 3's state is now 1.05 s old, 2's 0.95 s
    assert set(link.view(now=T0)) == {2, 3}
    clock.t = T0 + 2
    assert link.view() == {}


def test_rejections_counted_per_reason() -> None:
    link, _, _ = make_link()
    good = state(2, 1, T0)
    feed_state(link, 2, good)
    feed_state(link, 2, good)  # replay
    feed_state(link, 2, b"junk")  # decode
    feed_state(link, 2, AgentState(2, 9, round(T0 * 1000), 0, 0, 0, 0, 0, 0, 1).encode(b"v" * 32))
    feed_state(link, 7, state(7, 1, T0))  # foreign
    feed_state(link, 2, state(2, 2, T0 + 12))  # future: beyond peers.max_clock_offset (10 s)
    feed_state(link, 2, state(2, 3, T0 - 3))  # stale
    feed_state(link, 1, state(1, 1, T0))  # someone else claims our sysid
    feed_state(link, 3, state(3, 1, T0), key_sysid=2)  # signed state of 3 on 2's key
    link._on_state(FakeSample(state_key(SW, 2), None))  # type: ignore[arg-type]  # unreadable
    assert link.rejected() == {"decode": 3, "auth": 1, "foreign": 2, "future": 1, "stale": 1,
                               "replay": 1}  # fmt: skip
    assert link.counters()["clock_refused"] == 1
    assert set(link.view()) == {2}


def test_command_adopted_acked_and_queued() -> None:
    link, _, pub = make_link()
    cmd = OperatorCommand(255, CommandCode.GO, 3, 1, round(T0 * 1000))
    feed_cmd(link, cmd)
    info = link.epoch_info()
    assert (info.epoch, info.command, info.via, info.source) == (3, CommandCode.GO, "operator", 255)
    assert link.take_commands() == [cmd] and link.take_commands() == []
    assert pub.sent == []  # the callback never sends: acks go out from the daemon's thread
    st = link.publish_state(lat=1, lon=2, alt=3, vn=0, ve=0, vd=0, phase=2)
    assert st.epoch == 3 and st.command == CommandCode.GO  # the state relays the epoch
    ack = decode(pub.sent[0], KEY)
    assert isinstance(ack, Ack) and (ack.sysid, ack.epoch, ack.cmd_seq, ack.result) == (
        1, 3, 1, AckResult.ACCEPTED)  # fmt: skip
    assert isinstance(decode(pub.sent[1], KEY), AgentState)
    # a resend of the same epoch: acked again, not re-queued
    feed_cmd(link, OperatorCommand(255, CommandCode.GO, 3, 2, round(T0 * 1000) + 1))
    assert link.take_commands() == []
    # an older epoch: answered OUTDATED
    feed_cmd(link, OperatorCommand(255, CommandCode.ABORT, 2, 3, round(T0 * 1000) + 2))
    link.service()
    results = [decode(d, KEY).result for d in pub.sent[2:]]  # type: ignore[union-attr]
    assert results == [AckResult.ACCEPTED, AckResult.OUTDATED]
    assert link.epoch_info().epoch == 3


def test_commands_for_others_and_from_strangers() -> None:
    link, _, _ = make_link(operators=frozenset({200}))
    feed_cmd(link, OperatorCommand(255, CommandCode.GO, 1, 1, round(T0 * 1000)))  # not operator
    assert link.rejected()["foreign"] == 1
    feed_cmd(link, OperatorCommand(200, CommandCode.GO, 1, 2, round(T0 * 1000), target=2))
    assert link.counters()["ignored"] == 1 and link.epoch_info().epoch == 0
    feed_cmd(link, OperatorCommand(200, CommandCode.GO, 1, 3, round(T0 * 1000), target=1))
    assert link.epoch_info().epoch == 1


def test_manual_ack_mode() -> None:
    link, _, pub = make_link(auto_ack=False)
    cmd = OperatorCommand(255, CommandCode.GO, 1, 1, round(T0 * 1000))
    feed_cmd(link, cmd)
    link.service()
    assert pub.sent == []
    (got,) = link.take_commands()
    link.ack(got, AckResult.REJECTED)
    ack = decode(pub.sent[0], KEY)
    assert isinstance(ack, Ack) and ack.result == AckResult.REJECTED
    # a resend of the epoch already decided is answered without asking the daemon again
    feed_cmd(link, OperatorCommand(255, CommandCode.GO, 1, 2, round(T0 * 1000) + 1))
    link.service()
    assert link.take_commands() == [] and len(pub.sent) == 2
    assert decode(pub.sent[1], KEY).result == AckResult.REJECTED  # type: ignore[union-attr]


def test_epoch_followed_from_peer_state() -> None:
    link, _, _ = make_link()
    feed_state(link, 2, state(2, 1, T0, epoch=4, command=CommandCode.GO, phase=2))
    info = link.epoch_info()
    assert (info.epoch, info.command, info.via, info.source) == (4, CommandCode.GO, "peer", 2)
    # an older or equal epoch never moves it back
    feed_state(link, 3, state(3, 1, T0, epoch=2, command=CommandCode.ABORT))
    assert link.epoch_info().epoch == 4
    # a forged newer epoch does nothing
    feed_state(link, 3, AgentState(3, 2, round(T0 * 1000), 0, 0, 0, 0, 0, 0, 1, 9,
                                   CommandCode.ABORT).encode(b"f" * 32))  # fmt: skip
    assert link.epoch_info().epoch == 4


def test_membership_events_are_hints_that_decide_nothing() -> None:
    link, clock, _ = make_link()

    def alive(sysid: int, kind: object) -> None:
        link._on_alive(FakeSample(alive_key(SW, sysid), FakePayload(b""), kind))

    alive(2, zenoh.SampleKind.PUT)
    alive(2, zenoh.SampleKind.PUT)  # duplicate: one join
    alive(1, zenoh.SampleKind.PUT)  # our own token: not news
    alive(9, zenoh.SampleKind.PUT)  # outside the team
    alive(3, zenoh.SampleKind.PUT)  # a token without a state: not in the view
    feed_state(link, 2, state(2, 1, T0))
    assert link.members() == {2, 3} and set(link.view()) == {2} and link.view()[2].alive
    for _ in range(50):  # anyone can drop and re-declare alive/2: the peer stays
        alive(2, zenoh.SampleKind.DELETE)
        assert set(link.view()) == {2}
        alive(2, zenoh.SampleKind.PUT)
    alive(2, zenoh.SampleKind.DELETE)
    assert link.members() == {3} and set(link.view()) == {2} and not link.view()[2].alive
    clock.t = T0 + 1.01  # it leaves when its last state goes stale (peers.timeout = 1 s)
    assert link.view() == {}
    events = [(e.kind, e.sysid) for e in link.take_membership_events()]
    assert events[:2] == [("join", 2), ("join", 3)] and len(events) == 2 + 101
    c = link.counters()
    assert (c["joins"], c["leaves"]) == (52, 51)


def test_hostile_keys_and_sizes_are_dropped_before_the_tag(caplog: pytest.LogCaptureFixture) -> None:
    """Each refusal counted under its reason, oversize payloads never copied, no traceback."""

    class Uncopied(FakePayload):
        copies = 0

        def to_bytes(self) -> bytes:
            Uncopied.copies += 1
            return self.data

    link, _, _ = make_link()
    good = state(2, 1, T0)
    for tail in ("\u0662", "\u00b2", "02", "0", "256", "-2", " 2"):
        link._on_state(FakeSample(f"vlswarm/{SW}/state/{tail}", FakePayload(good)))
        link._on_alive(FakeSample(f"vlswarm/{SW}/alive/{tail}", FakePayload(b"")))
    c = link.counters()
    assert (c["bad_keys"], c["decode"], c["joins"], c["callback_errors"]) == (14, 7, 0, 0)
    big = Uncopied(b"\0" * 1_000_000)
    for _ in range(20):
        link._on_state(FakeSample(state_key(SW, 2), big))
        link._on_command(FakeSample(cmd_key(SW), big))
    link._on_state(FakeSample(state_key(SW, 2), Uncopied(good + b"x")))  # one byte too many
    link._on_state(FakeSample(state_key(SW, 2), Uncopied(good[:-1])))  # short: not oversize
    assert Uncopied.copies == 0
    c = link.counters()
    assert (c["oversize"], c["decode"], c["auth"]) == (41, 7 + 42, 0)
    feed_state(link, 2, good, key_sysid=3)  # 2's signed state on 3's key: refused before its tag
    assert link.counters()["decode"] == 50 and link.view() == {}
    feed_state(link, 2, good)
    assert set(link.view()) == {2} and link.counters()["accepted"] == 1
    assert "Traceback" not in caplog.text
    # One line for each of the two reasons, in spite of 50 drops and 14 bad keys.
    lines = [r for r in caplog.records if r.name == "vlswarm.peers" and r.levelname == "WARNING"]
    assert len(lines) == 2, [r.getMessage() for r in lines]


def test_publish_without_session_counts_errors() -> None:
    link = PeerLink(PeerLinkConfig(swarm=SW, sysid=1), KEY)
    link.publish_state(lat=0, lon=0, alt=0, vn=0, ve=0, vd=0, phase=0)
    assert link.counters()["send_errors"] == 1
    with pytest.raises(ValueError):
        link.publish_state(lat=0, lon=0, alt=0, vn=0, ve=0, vd=0, phase=5)


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        PeerLinkConfig(swarm="bad/name", sysid=1)
    with pytest.raises(ValueError):
        PeerLinkConfig(swarm="ok", sysid=0)


def test_a_bug_in_a_callback_is_contained(monkeypatch: pytest.MonkeyPatch) -> None:
    link, _, _ = make_link()

    def boom(*_a: object) -> None:
        raise RuntimeError("bug")

    monkeypatch.setattr(link._rx, "accept", boom)
    feed_state(link, 2, state(2, 1, T0))  # must not raise into Zenoh's thread
    assert link.counters()["callback_errors"] == 1


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=100), st.sampled_from(["state", "cmd"]))
def test_fuzz_callbacks_only_count(data: bytes, where: str) -> None:
    """Random payloads on the state or command key: dropped and counted, nothing raised."""
    link, _, pub = make_link()
    if where == "state":
        feed_state(link, 2, data)
    else:
        link._on_command(FakeSample(cmd_key(SW), FakePayload(data)))
    c = link.counters()
    assert c["callback_errors"] == 0
    assert c["decode"] + c["auth"] == 1
    assert link.view() == {} and link.epoch_info().epoch == 0 and pub.sent == []


def test_peers_seconds_apart_are_live_and_warned_once() -> None:
    """2 runs 3 s ahead of us, 3 runs 12 s behind (past peers.max_clock_offset = 10 s)."""
    from protocol import Event, Status

    link, clock, pub = make_link()
    link._pub_status = pub
    for k in range(30):
        clock.t = T0 + 0.1 * k
        feed_state(link, 2, state(2, k, clock.t + 3.0 - 0.01))
        feed_state(link, 3, state(3, k, clock.t - 12.0))
        link.service()
    assert set(link.view()) == {2} and link.view()[2].age == pytest.approx(0.0, abs=1e-3)
    assert link.clock_offsets() == {2: pytest.approx(2.99)}
    c = link.counters()
    assert c["stale"] == 30 and c["clock_refused"] == 30 and c["future"] == 0
    events = [m for m in map(lambda d: decode(d, KEY), pub.sent) if isinstance(m, Event)]
    # One warning each in 3 s (rate-limited): 2 accepted but off, 3 refused.
    assert sorted(e.text for e in events) == ["peer 2 clock +3.0s", "peer 3 clock -12.0s: refused"]
    assert c["clock_warnings"] == 2
    link.publish_status(mode=None, health=0, airspeed=0.0, slot_distance=None, peers=1, telemetry_age=None)
    st = decode(pub.sent[-1], KEY)
    assert isinstance(st, Status) and st.clock_peer == 2 and st.clock_offset == pytest.approx(2.99)
    # A recorder replays 2's states: all refused, the estimate unmoved.
    for k in range(30):
        feed_state(link, 2, state(2, k, T0 + 0.1 * k + 3.0 - 0.01))
    c2 = link.counters()
    assert c2["replay"] + c2["stale"] - c["stale"] == 30 and c2["replay"] >= 10  # the last second: replay
    assert link.clock_offsets() == {2: pytest.approx(2.99)}


def test_command_stamped_on_a_peers_clock_is_obeyed() -> None:
    """The operator stamps commands on the swarm's clock, i.e. one agent's: 2's, 3 s ahead."""
    link, _, _ = make_link()
    feed_state(link, 2, state(2, 1, T0 + 3.0))
    feed_cmd(link, OperatorCommand(255, CommandCode.GO, 1, 1, round((T0 + 3.2) * 1000)))
    assert [c.epoch for c in link.take_commands()] == [1]
    feed_cmd(link, OperatorCommand(255, CommandCode.ABORT, 2, 2, round((T0 + 4.0) * 1000)))
    assert link.take_commands() == [] and link.rejected()["future"] == 1  # ahead of every clock
