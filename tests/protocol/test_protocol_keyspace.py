"""The key space parses what arrives from the network strictly: a sysid is ASCII 1..255."""

from __future__ import annotations

import pytest

from protocol import keyspace
from protocol.errors import KeyspaceError


@pytest.mark.parametrize("tail", [
    "\u0662",  # ARABIC-INDIC DIGIT TWO: int() reads it as 2
    "\u00b2",  # SUPERSCRIPT TWO: isdigit() is True, int() raises ValueError
    "\uff12",  # FULLWIDTH DIGIT TWO
    "\u0967",  # DEVANAGARI DIGIT ONE
    "\U0001d7d0",  # MATHEMATICAL BOLD DIGIT TWO
    "\u2460",  # CIRCLED DIGIT ONE (isdigit() is True)
    "1\u0662",  # an ASCII digit then an Arabic-Indic one
    "\u00b9\u00b2",  # SUPERSCRIPT ONE TWO
    "",
    "007",  # not the form we publish: one sysid would have two names
    "02",
    "00",
    "0",
    "000",
    "256",
    "999",
    "1000",
    "-1",
    "+1",
    "-0",
    " 1",
    "1 ",
    "\t1",
    "1\n",
    "1\x00",
    "0x1",
    "1.0",
    "12a",
    "1_0",
    "1e2",
    "99999999999999999999999",
    "*",
])
def test_hostile_sysids_are_refused(tail: str) -> None:
    key = f"vlswarm/paper/alive/{tail}"
    assert keyspace.parse_sysid(tail) is None
    assert keyspace.try_sysid_of(key) is None
    with pytest.raises(KeyspaceError):  # only KeyspaceError, which every callback catches
        keyspace.sysid_of(key)


@pytest.mark.parametrize(("tail", "sysid"), [("1", 1), ("2", 2), ("42", 42), ("255", 255)])
def test_canonical_sysids_are_read(tail: str, sysid: int) -> None:
    assert keyspace.parse_sysid(tail) == sysid
    assert keyspace.sysid_of(f"vlswarm/paper/state/{tail}") == sysid
    assert keyspace.try_sysid_of(keyspace.alive_key("paper", sysid)) == sysid


def test_what_is_not_a_string_is_not_a_sysid() -> None:
    class Hostile:
        def __str__(self) -> str:
            raise RuntimeError("boom")

    assert keyspace.parse_sysid(None) is None
    assert keyspace.parse_sysid(2) is None  # type: ignore[arg-type]
    assert keyspace.try_sysid_of(Hostile()) is None
    assert keyspace.try_sysid_of("vlswarm/paper/cmd") is None


@pytest.mark.parametrize("name", ["alpha:1", "a b", "a/b", "a*", "$x", "a#", "a?", "x" * 65, "",
                                  "alpha\n", "\u0665", "caf\u00e9", "a@b"])
def test_one_swarm_name_rule(name: str) -> None:
    with pytest.raises(KeyspaceError, match="1-64 of"):
        keyspace.check_swarm(name)
    with pytest.raises(KeyspaceError):
        keyspace.prefix(name)


@pytest.mark.parametrize("name", ["paper", "Team_2.b-3", "x" * 64, "a"])
def test_swarm_names_that_follow_the_rule(name: str) -> None:
    assert keyspace.check_swarm(name) == name
    assert keyspace.state_key(name, 3) == f"vlswarm/{name}/state/3"


def test_bool_is_not_a_sysid() -> None:
    with pytest.raises(KeyspaceError):
        keyspace.state_key("paper", True)


@pytest.mark.integration
def test_hostile_liveliness_tokens_over_real_zenoh_are_ignored_without_errors(caplog) -> None:
    """``alive/٢`` once joined as sysid 2; ``alive/²`` raised in a callback thousands of times."""
    import time

    from onboard.adapters.peers import PeerLink, PeerLinkConfig
    from protocol.shared.zenoh_session import ZenohSettings, open_session
    from sitl.ports import free_ports

    port = free_ports(1)[0]
    agent = PeerLink(PeerLinkConfig(swarm="paper", sysid=1, team=frozenset({1, 2, 3}),
                                    zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))), bytes(range(32)))
    agent.open()
    hostile = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    tokens = []
    try:
        for tail in ("\u0662", "\u00b2", "007", "256", "-1", "3"):  # "3" last: the control
            tokens.append(hostile.liveliness().declare_token(f"vlswarm/paper/alive/{tail}"))
        deadline = time.monotonic() + 10
        joined: list[int] = []
        while 3 not in joined:
            joined += [e.sysid for e in agent.take_membership_events() if e.kind == "join"]
            assert time.monotonic() < deadline, "the control token alive/3 never arrived"
            time.sleep(0.01)
        assert joined == [3]  # not 2 for '٢', nor 7 for '007'
        assert agent.counters()["callback_errors"] == 0
        assert "Traceback" not in caplog.text
    finally:
        for t in tokens:
            t.undeclare()
        hostile.close()
        agent.close()
