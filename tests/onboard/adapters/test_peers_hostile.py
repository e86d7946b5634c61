"""A keyless peer on the swarm's Zenoh (real sessions on loopback, multicast scouting off,
explicit endpoints): hostile liveliness tokens, garbage and oversize payloads.

What the attacker does was found by an adversarial run: ``alive/٢`` toggled at 50 Hz made the
agents drop member 2 on most ticks, ``alive/²`` raised in a callback thousands of times, 1 MB
payloads left each daemon holding ~115 MB. Here every refusal is counted exactly (the attacker
puts with congestion control BLOCK: nothing of its is lost on the way), the membership (the
view) never loses a member, and nothing is logged with a traceback.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh
from support import wait_until

from onboard.adapters.peers import MAX_RATE_HZ, PeerLink, PeerLinkConfig
from protocol.keyspace import cmd_key, state_key
from protocol.messages import MsgType, size_of
from protocol.shared.zenoh_session import MAX_PAYLOAD, ZenohSettings, open_session
from sitl.ports import free_ports

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

KEY = bytes(range(140, 172))
SWARM = "hostile"
TEAM = frozenset({1, 2, 3})
BAD_TAILS = ("\u0662", "\u00b2", "\uff12", "02", "0", "256", "-2", "2x")


class Pair:
    """Agents 1 and 2 of team {1, 2, 3} ticking at 10 Hz; each tick records whom 1 sees.

    ``max_rate_hz`` None: no Zenoh rate limit, so that every hostile message reaches the link."""

    def __init__(self, max_rate_hz: float | None = None) -> None:
        ports = free_ports(2)
        self.endpoints = [f"tcp/127.0.0.1:{p}" for p in ports]
        self.links = {
            k: PeerLink(PeerLinkConfig(swarm=SWARM, sysid=k, team=TEAM, max_rate_hz=max_rate_hz, zenoh=ZenohSettings(
                listen=(self.endpoints[k - 1],), connect=tuple(self.endpoints[:k - 1]))), KEY)
            for k in (1, 2)
        }  # fmt: skip
        for link in self.links.values():
            link.open()
        self.seen_by_1: list[frozenset[int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._thread.start()

    def _tick(self) -> None:
        while not self._stop.wait(0.1):
            for k, link in self.links.items():
                link.publish_state(lat=43.5 + k * 1e-4, lon=1.45, alt=150.0, vn=15.0, ve=0.0, vd=0.0, phase=3)
            self.seen_by_1.append(frozenset(self.links[1].view()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for link in self.links.values():
            link.close()


@pytest.fixture(params=[None], ids=["unlimited"])
def pair(request: pytest.FixtureRequest) -> Iterator[Pair]:
    p = Pair(request.param)
    try:
        wait_until(lambda: 2 in p.links[1].view() and 1 in p.links[2].view(), 10, "1 and 2 hear each other")
        yield p
    finally:
        p.close()


def test_keyless_tokens_garbage_and_oversize_payloads(pair: Pair, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    link = pair.links[1]
    before = link.counters()
    ticks0 = len(pair.seen_by_1)
    n_big, n_forged, n_misplaced, n_toggles = 20, 200, 50, 100
    state_size, command_size = size_of(MsgType.STATE), size_of(MsgType.COMMAND)
    attacker = open_session(ZenohSettings(connect=tuple(pair.endpoints)))
    tokens = []
    try:
        put = attacker.put
        block = zenoh.CongestionControl.BLOCK
        for tail in BAD_TAILS:
            tokens.append(attacker.liveliness().declare_token(f"vlswarm/{SWARM}/alive/{tail}"))
            put(f"vlswarm/{SWARM}/state/{tail}", b"\x02\x01\x02" + os.urandom(state_size - 3),
                congestion_control=block)
        tokens.append(attacker.liveliness().declare_token(f"vlswarm/{SWARM}/alive/3"))  # a member never heard
        for _ in range(n_toggles):  # 2's token dropped and re-declared by someone else
            attacker.liveliness().declare_token(f"vlswarm/{SWARM}/alive/2").undeclare()
        big = b"\x02\x01\x02" + bytes(1_000_000)  # dropped by Zenoh's low-pass filter: never seen
        mid = b"\x02\x01\x02" + bytes(MAX_PAYLOAD - 3)  # within the filter: the link's size check
        for _ in range(n_big):
            put(state_key(SWARM, 2), big, congestion_control=block)
            put(cmd_key(SWARM), big, congestion_control=block)
            put(state_key(SWARM, 2), mid, congestion_control=block)
            put(cmd_key(SWARM), mid, congestion_control=block)
        for _ in range(n_forged):  # the right size and header: only the tag gives them away
            put(state_key(SWARM, 2), b"\x02\x01\x02" + os.urandom(state_size - 3), congestion_control=block)
            put(cmd_key(SWARM), b"\x02\x02\xff" + os.urandom(command_size - 3), congestion_control=block)
        for _ in range(n_misplaced):  # claims to be 3, on 2's key: refused without the tag
            put(state_key(SWARM, 2), b"\x02\x01\x03" + os.urandom(state_size - 3), congestion_control=block)
        expected = {"oversize": 2 * n_big, "decode": 2 * n_big + n_misplaced, "auth": 2 * n_forged,
                    "bad_keys": len(BAD_TAILS)}  # fmt: skip

        def counted() -> dict[str, int]:
            c = link.counters()
            return {k: c[k] - before[k] for k in expected}

        wait_until(lambda: counted() == expected, 20, f"the attack counted as {expected}")
        # Tokens: hints. 3 holds one and was never heard: not a member; 2 never left.
        assert 3 in link.members() and 3 not in link.view()
        wait_until(lambda: len(pair.seen_by_1) >= ticks0 + 10, 5, "ten more ticks")
        assert counted() == expected  # nothing late: states on bad keys were never even routed to us
    finally:
        for t in tokens:
            t.undeclare()
        attacker.close()
    after = link.counters()
    seen = pair.seen_by_1[ticks0:]
    assert len(seen) >= 10 and all(s == {2} for s in seen), seen  # member 2 on every tick, nothing else
    assert after["callback_errors"] == 0 and after["accepted"] > before["accepted"]
    assert pair.links[2].counters()["callback_errors"] == 0
    assert "Traceback" not in caplog.text and not any(r.exc_info for r in caplog.records)
    # Rate-limited: one line per reason (decode, auth, bad key) in spite of ~500 drops.
    drops = [r for r in caplog.records if r.name == "vlswarm.peers" and r.getMessage().startswith("dropped")]
    assert len(drops) <= 2 * 3, [r.getMessage() for r in drops]


def test_a_flood_on_keys_outside_the_team_never_reaches_the_link(pair: Pair) -> None:
    """With a team, the link subscribes to its members' keys only: Zenoh does not route the rest."""
    link = pair.links[1]
    before = link.counters()
    attacker = open_session(ZenohSettings(connect=tuple(pair.endpoints)))
    try:
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 1.0:
            for tail in ("\u00b2", "9", "255", "x"):
                attacker.put(f"vlswarm/{SWARM}/state/{tail}", b"\x02\x01\x09" + bytes(60))
                n += 1
        # The control: a forged state on a member's key, sent last, is counted (so the rest had
        # their chance to arrive first).
        attacker.put(state_key(SWARM, 2), b"\x02\x01\x02" + bytes(60), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: link.counters()["auth"] == before["auth"] + 1, 10, "the control state counted")
    finally:
        attacker.close()
    after = link.counters()
    assert n > 1000
    assert {k: after[k] - before[k] for k in ("decode", "bad_keys", "foreign", "oversize")} == dict.fromkeys(
        ("decode", "bad_keys", "foreign", "oversize"), 0)


@pytest.mark.parametrize("pair", [MAX_RATE_HZ], ids=["limited"], indirect=True)
def test_zenoh_limits_a_flood_on_a_members_key_per_sender(pair: Pair) -> None:
    """Forged states on 2's key as fast as the attacker can put them: Zenoh lets at most
    MAX_RATE_HZ a second of them through to the HMAC, and 2's genuine states (from another
    session) all the same: 2 is in the view on every tick."""
    link = pair.links[1]
    before = link.counters()
    ticks0 = len(pair.seen_by_1)
    attacker = open_session(ZenohSettings(connect=tuple(pair.endpoints)))
    forged = b"\x02\x01\x02" + bytes(size_of(MsgType.STATE) - 3)
    try:
        pub = attacker.declare_publisher(state_key(SWARM, 2), congestion_control=zenoh.CongestionControl.BLOCK)
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 1.5 or len(pair.seen_by_1) < ticks0 + 10:
            pub.put(forged)
            n += 1
        wall = time.monotonic() - t0
        wait_until(lambda: link.counters()["auth"] > before["auth"], 5, "some forged states counted")
    finally:
        attacker.close()
    refused = link.counters()["auth"] - before["auth"]
    assert n > 4 * MAX_RATE_HZ * wall  # the attacker did flood, well above the limit
    assert 1 <= refused <= MAX_RATE_HZ * (wall + 0.5), (refused, n, wall)
    seen = pair.seen_by_1[ticks0:]
    assert len(seen) >= 10 and all(s == {2} for s in seen), seen
