"""The agreed team (onboard/agent/membership.py) as a pure function of what each agent hears."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from onboard.agent.membership import MAX_TEAM, Membership, Rules, mask_of, members_of
from sitl.links import LinkPlan, parse_cut, parse_outage, parse_partition

TEAM = (1, 2, 3)
ALL = 0b111


def cols(peers: list[tuple[int, int, int, int, int]]):
    """(sysid, phase, epoch, team mask, heard mask) rows as the update's columns."""
    a = np.array(peers, dtype=np.int64).reshape(-1, 5)
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]


def start(sysid: int = 1) -> Membership:
    """An agent that flew Phase 1 with the whole team and took the go (epoch 1)."""
    m = Membership(sysid, TEAM, Rules(hold_s=45.0))
    others = [s for s in TEAM if s != sysid]
    m.update(0.0, 1, 0, *cols([(s, 1, 0, ALL, ALL) for s in others]))
    m.observe(0.0, TEAM, np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(2), np.zeros(2), True, frozenset(TEAM))
    v = m.update(0.1, 2, 1, *cols([(s, 1, 0, ALL, ALL) for s in others]))
    assert v.team == frozenset(TEAM) and not v.ghosts
    return m


def test_masks_round_trip():
    assert mask_of([1, 3], TEAM) == 0b101 and members_of(0b101, TEAM) == (1, 3)
    assert mask_of([99], TEAM) == 0
    assert MAX_TEAM == 32


def test_a_member_heard_through_a_peer_keeps_its_slot_for_as_long():
    m = start(1)
    for t in np.arange(1.0, 120.0, 1.0):  # 3 silent for 2 min, but 2 still hears it
        v = m.update(float(t), 3, 1, *cols([(2, 3, 1, ALL, ALL)]))
    assert v.team == frozenset(TEAM) and v.ghosts == (3,) and v.quorate


def test_a_silent_member_is_dropped_after_the_hold_off_and_taken_back_when_heard():
    m = start(1)
    v = m.update(45.0, 3, 1, *cols([(2, 3, 1, ALL, 0b011)]))
    assert v.ghosts == (3,) and v.team == frozenset(TEAM)
    v = m.update(45.2, 3, 1, *cols([(2, 3, 1, 0b011, 0b011)]))
    assert v.team == frozenset({1, 2}) and not v.ghosts and any("3 dropped" in e for e in v.events)
    v = m.update(60.0, 3, 1, *cols([(2, 3, 1, 0b011, ALL), (3, 3, 1, 0b100, ALL)]))
    assert v.team == frozenset(TEAM) and any("3 taken back" in e for e in v.events)


def test_the_minority_of_a_partition_has_no_quorum():
    m = start(3)
    v = m.update(10.0, 2, 1, *cols([]))
    assert v.team == frozenset(TEAM) and v.ghosts == (1, 2) and not v.quorate
    two = start(1)
    v = two.update(10.0, 2, 1, *cols([(2, 2, 1, ALL, 0b011)]))
    assert v.ghosts == (3,) and v.quorate


def test_a_joiner_is_not_taken_in_and_knows_it():
    m = start(1)
    v = m.update(5.0, 4, 1, *cols([(2, 4, 1, ALL, ALL), (3, 4, 1, ALL, ALL), (4, 4, 1, 0, 0)]))
    assert v.team == frozenset(TEAM) and not v.real[2]
    j = Membership(4, (1, 2, 3, 4))
    v = j.update(5.0, 4, 1, *cols([(1, 4, 1, 0b0111, 0b1111), (2, 4, 1, 0b0111, 0b1111)]))
    assert v.team == frozenset({4}) and v.outsider


def test_ghosts_keep_their_offset_from_the_centroid():
    m = start(1)
    m.offsets.clear()
    X = np.add([[10.0, 0.0], [-5.0, 8.66], [-5.0, -8.66]], (100.0, 50.0))
    m.observe(1.0, TEAM, X, np.tile([15.0, 0.0], (3, 1)), np.array([100.0, 50.0]), np.array([15.0, 0.0]),
              False, frozenset(TEAM))
    # 3 s later 1 and 2 have moved 45 m east in their slots: the ghost of 3 is in its slot too.
    G, W = m.ghost_rows(4.0, (3,), True, np.add(X[:2], (45.0, 0.0)), np.tile([15.0, 0.0], (2, 1)), (0.0, 0.0), 0.0)
    assert G[0] == pytest.approx(np.add(X[2], (45.0, 0.0))) and W[0] == pytest.approx([15.0, 0.0])


def test_link_fault_specs():
    p = parse_partition("1,2|3@100-130")
    plan = LinkPlan(partitions=(p,), cuts=(parse_cut("1>3@200-230"),), outages=(parse_outage("300-310"),))
    assert plan.blocked(1, 3, 100.0) and plan.blocked(3, 2, 129.9) and not plan.blocked(1, 2, 110.0)
    assert not plan.blocked(1, 3, 130.0)
    assert plan.blocked(1, 3, 210.0) and not plan.blocked(3, 1, 210.0)
    assert plan.blocked(2, 1, 305.0) and not plan.active(250.0) and plan.healed_at == 310.0
    assert [w["kind"] for w in plan.windows()] == ["partition", "cut", "outage"]
    assert str(p) == "1,2|3@100-130"
    for bad in ("1,2@100-130", "1,2|3", "1,2|3@130-100", "1,2|2@1-2", "1>1@1-2", "1-3@1-2", "x>3@1-2", "5-"):
        with pytest.raises(argparse.ArgumentTypeError):
            (parse_cut if ">" in bad else parse_outage if "@" not in bad else parse_partition)(bad)
