"""PeerLink over real Zenoh sessions on loopback (multicast scouting off, explicit endpoints)."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator

import pytest
from support import ROOT, wait_until

from onboard.adapters.peers import PeerLink, PeerLinkConfig
from protocol import AgentState, CommandCode, OperatorCommand
from protocol.commander import Commander
from protocol.keyspace import cmd_key, state_key
from protocol.shared.zenoh_session import ZenohSettings, open_session
from sitl.ports import free_ports

pytestmark = pytest.mark.integration

KEY = bytes(range(100, 132))
SWARM = "itest"
TEAM = frozenset({1, 2, 3, 4})


class Swarm:
    """Agents on loopback, each ticking publish_state at 10 Hz like the daemon would."""

    def __init__(self) -> None:
        self.ports: dict[int, int] = {}
        self.links: dict[int, PeerLink] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._thread.start()

    def endpoints(self, exclude: int | None = None) -> tuple[str, ...]:
        return tuple(f"tcp/127.0.0.1:{p}" for k, p in self.ports.items() if k != exclude)

    def add(self, sysid: int, **cfg: object) -> PeerLink:
        # Bursts of bad messages on one key are put here: Zenoh's per-session rate limit
        # (test_peers_hostile.py) would let only the first of each burst through.
        cfg.setdefault("max_rate_hz", None)
        port = self.ports.setdefault(sysid, free_ports(1)[0])
        settings = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",),
                                 connect=self.endpoints(exclude=sysid))  # fmt: skip
        link = PeerLink(
            PeerLinkConfig(swarm=SWARM, sysid=sysid, team=TEAM, zenoh=settings, **cfg), KEY  # type: ignore[arg-type]
        )
        link.open()
        with self._lock:
            self.links[sysid] = link
        return link

    def remove(self, sysid: int) -> None:
        with self._lock:
            link = self.links.pop(sysid)
        link.close()

    def _tick(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                links = list(self.links.items())
            for k, link in links:
                link.publish_state(lat=43.5 + k * 1e-4, lon=1.45, alt=150.0 + 20 * k, vn=15.0,
                                   ve=-2.5, vd=0.0, phase=1, flags=k)  # fmt: skip
            self._stop.wait(0.1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for k in list(self.links):
            self.remove(k)


@pytest.fixture
def swarm() -> Iterator[Swarm]:
    s = Swarm()
    try:
        for k in (1, 2, 3):
            s.add(k)
        wait_until(lambda: all(len(s.links[k].view()) == 2 for k in (1, 2, 3)), 10, "full mesh")
        yield s
    finally:
        s.close()


def test_states_flow_both_ways(swarm: Swarm) -> None:
    for k, link in swarm.links.items():
        view = link.view()
        assert set(view) == {1, 2, 3} - {k}
        for j, entry in view.items():
            st = entry.state
            assert st.sysid == j and st.flags == j and st.phase == 1
            assert st.lat == pytest.approx(43.5 + j * 1e-4, abs=2e-7)
            assert st.alt == pytest.approx(150.0 + 20 * j)
            assert st.vel_ned[:2] == pytest.approx((15.0, -2.5))
            assert 0 <= entry.age < 1.0 and entry.alive
        c = link.counters()
        assert c["accepted"] > 0 and c["sent"] > 0
        assert all(c[r] == 0 for r in ("decode", "auth", "replay", "stale", "foreign", "future"))


def test_closed_session_is_a_leave(swarm: Swarm) -> None:
    for link in swarm.links.values():
        link.take_membership_events()
    swarm.remove(3)
    t0 = time.monotonic()
    wait_until(lambda: all(3 not in swarm.links[k].view() for k in (1, 2)), 3, "3 leaves")
    assert time.monotonic() - t0 < 3
    for k in (1, 2):
        link = swarm.links[k]
        assert 3 not in link.members()
        assert [(e.kind, e.sysid) for e in link.take_membership_events()] == [("leave", 3)]
        assert link.counters()["leaves"] == 1


def test_late_joiner_is_seen(swarm: Swarm) -> None:
    late = swarm.add(4)
    wait_until(lambda: set(late.view()) == {1, 2, 3}, 10, "late joiner sees the team")
    wait_until(lambda: all(4 in swarm.links[k].view() for k in (1, 2, 3)), 10, "team sees 4")
    for k in (1, 2, 3):
        assert ("join", 4) in [(e.kind, e.sysid) for e in swarm.links[k].take_membership_events()]
    assert late.members() == {1, 2, 3}


def _operator(swarm: Swarm) -> tuple[object, Commander]:
    session = open_session(ZenohSettings(connect=swarm.endpoints()))
    return session, Commander(session, SWARM, KEY)


def test_go_reaches_all_and_is_acked(swarm: Swarm) -> None:
    session, commander = _operator(swarm)
    with session, commander:  # type: ignore[attr-defined]
        res = commander.send(CommandCode.GO, {1, 2, 3}, timeout=5)
        assert res.ok and res.epoch == 1 and set(res.acks) == {1, 2, 3}, res
        for k, link in swarm.links.items():
            info = link.epoch_info()
            assert (info.epoch, info.command, info.via, info.source) == (1, CommandCode.GO,
                                                                          "operator", 255)
            cmds = link.take_commands()
            assert [(c.code, c.epoch) for c in cmds] == [(CommandCode.GO, 1)], k
        # The agents now publish epoch 1; an abort gets a fresh epoch 2.
        wait_until(lambda: all(s.epoch == 1 for s in commander.states().values()), 3)
        res = commander.send(CommandCode.ABORT, {1, 2, 3}, timeout=5)
        assert res.ok and res.epoch == 2
        assert all(link.epoch_info().command == CommandCode.ABORT for link in swarm.links.values())
        # An old epoch is answered OUTDATED, not obeyed.
        res = commander.send(CommandCode.GO, {1, 2, 3}, timeout=5, epoch=1)
        assert not res.ok and {a.result.name for a in res.acks.values()} == {"OUTDATED"}
        assert all(link.epoch_info().epoch == 2 for link in swarm.links.values())


def test_agent_that_missed_go_follows_its_peers(swarm: Swarm) -> None:
    session, commander = _operator(swarm)
    with session, commander:  # type: ignore[attr-defined]
        # Address 1 and 2 only: agent 3 never gets the command (as if its radio missed it).
        for k in (1, 2):
            res = commander.send(CommandCode.GO, {k}, timeout=5, target=k, epoch=5)
            assert res.ok
        wait_until(lambda: swarm.links[3].epoch_info().epoch == 5, 3, "3 follows epoch 5")
        info = swarm.links[3].epoch_info()
        assert info.command == CommandCode.GO and info.via == "peer" and info.source in (1, 2)
        assert swarm.links[3].take_commands() == []
        assert swarm.links[3].counters()["ignored"] >= 2
        # A late joiner follows too, and none is left behind.
        late = swarm.add(4)
        wait_until(lambda: late.epoch_info().epoch == 5, 10, "late joiner follows epoch 5")
        assert late.epoch_info().via == "peer"


def test_bad_input_on_the_wire_is_counted(swarm: Swarm) -> None:
    """Garbage, forgeries, replays, outsiders and future timestamps: dropped and counted."""
    link = swarm.links[1]
    now_ms = round(time.time() * 1000)

    def st(sysid: int, seq: int, t: int, key: bytes = KEY) -> bytes:
        return AgentState(sysid, seq, t, 0, 0, 0, 0, 0, 0, 1).encode(key)

    captured: list[bytes] = []
    with open_session(ZenohSettings(connect=swarm.endpoints())) as s:
        sub = s.declare_subscriber(state_key(SWARM, 2), lambda smp: captured.append(
            smp.payload.to_bytes()))  # fmt: skip
        wait_until(lambda: len(captured) >= 1, 3, "a state of agent 2")
        sub.undeclare()
        before = link.counters()
        sends = [
            (state_key(SWARM, 2), b"\x01\x01 random bytes"),  # decode
            (state_key(SWARM, 2), st(2, 1, now_ms, key=b"w" * 32)),  # auth (wrong key)
            (state_key(SWARM, 2), captured[0]),  # replay (agent 2 has since sent newer ones)
            (state_key(SWARM, 9), st(9, 1, now_ms)),  # not in the team: not subscribed, never routed to us
            (state_key(SWARM, 2), st(2, 2**31, now_ms + 60_000)),  # future
            (state_key(SWARM, 2), st(2, 2**31, now_ms - 60_000)),  # stale
            (cmd_key(SWARM), OperatorCommand(255, 1, 9, 1, now_ms).encode(b"w" * 32)),  # auth
        ]
        wait_until(lambda: 2 in link.view(), 3)
        for key, payload in sends:
            s.put(key, payload)
        expected = {"decode": 1, "auth": 2, "replay": 1, "foreign": 0, "future": 1, "stale": 1}

        def done() -> bool:
            c = link.counters()
            return all(c[r] - before[r] >= n for r, n in expected.items())

        wait_until(done, 5, "every bad message counted")
    after = link.counters()
    assert {r: after[r] - before[r] for r in expected} == expected
    assert link.epoch_info().epoch == 0  # the forged command did nothing
    assert 9 not in link.view()
    assert 2 in link.view()  # and agent 2 is still heard normally


# A daemon stand-in: the key comes from $VLSWARM_KEY, as a real daemon may take it.
_AGENT_SCRIPT = """
import sys, time
from onboard.adapters.peers import PeerLink, PeerLinkConfig
from protocol.keys import load_key
from protocol.shared.zenoh_session import ZenohSettings
swarm, listen, connect = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
cfg = PeerLinkConfig(swarm=swarm, sysid=4, team=frozenset({1, 2, 3, 4}),
                     zenoh=ZenohSettings(listen=(listen,), connect=tuple(connect)))
with PeerLink(cfg, load_key()) as link:
    while True:
        link.publish_state(lat=43.5, lon=1.45, alt=150.0, vn=15.0, ve=0.0, vd=0.0, phase=1)
        time.sleep(0.1)
"""


def test_killed_agent_drops_out_and_leaves(swarm: Swarm) -> None:
    """A crashed daemon (SIGKILL: no goodbye) leaves the view at once and the team soon."""
    import subprocess
    import sys

    port = free_ports(1)[0]
    proc = subprocess.Popen(
        [sys.executable, "-c", _AGENT_SCRIPT, SWARM, f"tcp/127.0.0.1:{port}",
         ",".join(swarm.endpoints())],
        cwd=ROOT,
        env={**os.environ, "VLSWARM_KEY": KEY.hex()},
    )  # fmt: skip
    try:
        wait_until(lambda: all(4 in swarm.links[k].view() for k in (1, 2, 3)), 15, "4 joins")
        for link in swarm.links.values():
            link.take_membership_events()
        proc.kill()
        proc.wait(5)
        t0 = time.monotonic()
        wait_until(lambda: all(4 not in swarm.links[k].view() for k in (1, 2, 3)), 3, "stale")
        assert time.monotonic() - t0 < 1.6  # the staleness limit (1 s) plus one tick
        wait_until(lambda: all(4 not in swarm.links[k].members() for k in (1, 2, 3)), 10,
                   "the token of a killed session expires with the transport lease")  # fmt: skip
        for k in (1, 2, 3):
            assert ("leave", 4) in [(e.kind, e.sysid) for e in swarm.links[k].take_membership_events()]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
