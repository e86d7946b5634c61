"""The ground station beside a keyless peer (real Zenoh sessions on loopback, multicast off,
explicit endpoints): hostile tokens and payloads neither add nor remove a member, nor block
``vl-gcs go``; every drop is counted and nothing is logged with a traceback.

Found by an adversarial run: a token for sysid 7 (no such agent) made ``vl-gcs go`` refuse with
"no state heard".
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from support import wait_until

from gcs.cli import run
from gcs.view import SwarmView
from onboard.adapters.peers import PeerLink, PeerLinkConfig
from protocol import CommandCode, Health
from protocol.ardupilot import PlaneMode
from protocol.flags import Flag
from protocol.keys import write_key_file
from protocol.keyspace import event_key, state_key, status_key
from protocol.messages import MsgType, size_of
from protocol.shared.zenoh_session import MAX_PAYLOAD, ZenohSettings, open_session
from sitl.ports import free_ports

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

KEY = bytes(range(90, 122))
SWARM = "gcshostile"
READY = Flag.ON_CIRCLE | Flag.PATTERN | Flag.READY
HEALTHY = Health.ARMED | Health.TELEMETRY | Health.POSITION | Health.COMMANDING


class Team:
    """Agents 1-3, ready in phase 1, publishing states at 10 Hz and statuses at 2 Hz."""

    def __init__(self) -> None:
        self.endpoints = [f"tcp/127.0.0.1:{p}" for p in free_ports(3)]
        self.links = {k: PeerLink(PeerLinkConfig(swarm=SWARM, sysid=k, zenoh=ZenohSettings(
            listen=(self.endpoints[k - 1],))), KEY) for k in (1, 2, 3)}  # fmt: skip
        for link in self.links.values():
            link.open()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._thread.start()

    def _tick(self) -> None:
        n = 0
        while not self._stop.wait(0.1):
            for k, link in self.links.items():
                link.publish_state(lat=43.56 + k * 1e-4, lon=1.48, alt=200.0 + 10 * k, vn=15.0, ve=0.0, vd=0.0,
                                   phase=1, flags=READY)
                if n % 5 == 0:
                    link.publish_status(mode=PlaneMode.GUIDED, health=HEALTHY, airspeed=15.0, slot_distance=2.0,
                                        peers=2, telemetry_age=0.1)
            n += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for link in self.links.values():
            link.close()


class Attacker:
    """A keyless session: tokens for 7 and for keys that are no sysid, garbage and oversize payloads."""

    TAILS = ("\u0662", "\u00b2", "007", "256", "-1")

    def __init__(self, endpoints: list[str]) -> None:
        self.session = open_session(ZenohSettings(connect=tuple(endpoints)))
        self.tokens = [self.session.liveliness().declare_token(f"vlswarm/{SWARM}/alive/{t}")
                       for t in (*self.TAILS, "7")]  # fmt: skip

    def attack(self, n: int) -> dict[str, int]:
        """Send ``n`` rounds; return what the view should count."""
        block = zenoh.CongestionControl.BLOCK
        put = self.session.put
        big = bytes(MAX_PAYLOAD)  # the largest Zenoh's low-pass filter lets through to the view
        state_size = size_of(MsgType.STATE)
        for _ in range(n):
            for tail in self.TAILS:  # bad keys: the view subscribes to state/*
                put(f"vlswarm/{SWARM}/state/{tail}", b"\x02\x01\x02" + os.urandom(state_size - 3),
                    congestion_control=block)
            put(status_key(SWARM, 1), big, congestion_control=block)
            put(state_key(SWARM, 2), big, congestion_control=block)
            put(event_key(SWARM, 3), b"\x02\x04\x03" + os.urandom(size_of(MsgType.EVENT) - 3),
                congestion_control=block)  # fmt: skip
            put(state_key(SWARM, 7), b"\x02\x01\x07" + os.urandom(state_size - 3), congestion_control=block)
        return {"bad_keys": n * len(self.TAILS) + len(self.TAILS), "oversize": 2 * n,
                "decode": n * (len(self.TAILS) + 2), "auth": 2 * n}

    def close(self) -> None:
        for t in self.tokens:
            t.undeclare()
        self.session.close()


@pytest.fixture
def team() -> Iterator[Team]:
    t = Team()
    try:
        yield t
    finally:
        t.close()


@pytest.fixture
def attacker(team: Team) -> Iterator[Attacker]:
    a = Attacker(team.endpoints)
    try:
        yield a
    finally:
        a.close()


def test_hostile_tokens_and_payloads_change_no_member(team: Team, attacker: Attacker,
                                                      caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    caplog.set_level(logging.DEBUG, logger="vlswarm.gcs")
    with open_session(ZenohSettings(connect=tuple(team.endpoints))) as s, SwarmView(s, SWARM, KEY) as view:
        assert view.wait_for(lambda v: v.members() == {1, 2, 3} and 7 in v.token_only(), 10)
        before = view.rejected()
        expected = attacker.attack(20)

        def counted() -> dict[str, int]:
            now = view.rejected()
            return {"bad_keys": view.bad_keys, "oversize": view.oversize,
                    "decode": now["decode"] - before["decode"], "auth": now["auth"] - before["auth"]}

        wait_until(lambda: counted() == expected, 20, f"the attack counted as {expected}")
        assert view.members() == {1, 2, 3} and view.token_only() == {7}
        agents = view.agents()
        assert agents[7].state is None and agents[7].alive  # shown, as "token only"
        assert view.callback_errors == 0
    assert "Traceback" not in caplog.text and not any(r.exc_info for r in caplog.records)
    drops = [r for r in caplog.records if r.name == "vlswarm.gcs" and r.getMessage().startswith("dropped")]
    assert len(drops) <= 2 * 3, [r.getMessage() for r in drops]  # decode, auth, bad key: one line each


def test_go_is_not_blocked_by_a_token_without_a_state(team: Team, attacker: Attacker, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    key_file = tmp_path / "swarm.key"
    write_key_file(key_file, KEY)
    conf = tmp_path / "zenoh.json5"
    conf.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": team.endpoints}, "listen": {"endpoints": []},
                                "scouting": {"multicast": {"enabled": False}}}))  # fmt: skip
    attacker.attack(2)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        run(["--zenoh-config", str(conf), "--key-file", str(key_file), "--swarm", SWARM, "go", "--wait", "2"])
    out, err = capsys.readouterr()
    assert exc.value.code == 0, (out, err)
    assert "GO epoch" in out and "accepted by all 3" in out
    assert "token only (no authenticated state, not members): sysid 7" in out
    assert "sysid 7: " not in out and "Traceback" not in err
    for k, link in team.links.items():
        assert [c.code for c in link.take_commands()] == [CommandCode.GO], k
