"""The phase manager as a pure state machine: commands, epochs, adoption, membership."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import PAPER

from onboard.agent.phases import Flag, Kinematics, Order, PeerState, Phase, PhaseManager
from onboard.mission import load
from protocol.messages import CommandCode


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


def on_circle(m, theta: float, alt: float = 60.0) -> Kinematics:
    c, R, w = m.waiting.center, m.waiting.R0, m.waiting.omega0
    pos = (c.east + R * math.cos(theta), c.north + R * math.sin(theta), alt)
    vel = (-R * w * math.sin(theta), R * w * math.cos(theta), 0.0)
    return Kinematics(pos, vel)


def peer(m, sysid, theta, phase=1, epoch=0, age=0.1, flags=0) -> PeerState:
    return PeerState(sysid, on_circle(m, theta), phase, epoch, flags, age)


def in_phase1(m, sysid=1) -> PhaseManager:
    pm = PhaseManager(m, sysid)
    pm.step(0.0, on_circle(m, 0.0), [], takeoff_done=True)
    assert pm.phase == Phase.WAIT
    return pm


def test_splay_held_for_dwell_makes_ready(mission):
    pm = in_phase1(mission)
    peers = [peer(mission, 2, 2 * math.pi / 3), peer(mission, 3, 4 * math.pi / 3)]
    t, d = 0.0, None
    while t < mission.transitions.dwell_s + 1.0:
        t += 0.1
        d = pm.step(t, on_circle(mission, 0.0), peers)
    assert d.flags & Flag.READY and d.setting.N == 3 and d.setting.M == 3
    assert d.potential - d.potential_min <= 1e-3  # peers extrapolated by their 0.1 s age
    # Bunched phases: no pattern, never ready.
    pm2 = in_phase1(mission)
    bunched = [peer(mission, 2, 0.3), peer(mission, 3, 0.6)]
    for i in range(200):
        d2 = pm2.step(0.1 * i, on_circle(mission, 0.0), bunched)
    assert not d2.flags & Flag.READY


def test_go_then_abort_with_epochs(mission):
    pm = in_phase1(mission)
    d = pm.step(1.0, on_circle(mission, 0.0), [], Order(CommandCode.GO, 1))
    assert (d.phase, d.epoch, d.setting.M) == (Phase.TRANSITION, 1, 1)
    stale = pm.step(1.1, on_circle(mission, 0.0), [], Order(CommandCode.ABORT, 1))
    assert stale.phase == Phase.TRANSITION  # same epoch: ignored, replays cannot move it
    d = pm.step(1.2, on_circle(mission, 0.0), [], Order(CommandCode.ABORT, 2))
    assert (d.phase, d.epoch, d.setting.M) == (Phase.WAIT, 2, 1)  # alone: the splay of one


def test_missed_command_followed_from_a_peer(mission):
    pm = in_phase1(mission)
    d = pm.step(1.0, on_circle(mission, 0.0), [peer(mission, 2, math.pi, phase=2, epoch=1)])
    assert (d.phase, d.epoch) == (Phase.TRANSITION, 1)
    # A later phase of the same epoch is adopted; an older epoch is not followed.
    d = pm.step(1.1, on_circle(mission, 0.0), [peer(mission, 2, 0.1, phase=3, epoch=1)])
    assert d.phase == Phase.FORMATION
    d = pm.step(1.2, on_circle(mission, 0.0), [peer(mission, 2, 0.1, phase=4, epoch=0)])
    assert d.phase == Phase.FORMATION


def test_membership_follows_live_peers(mission):
    pm = in_phase1(mission)
    peers = [peer(mission, 2, 2.0), peer(mission, 3, 4.0, age=mission.peers.timeout + 0.5)]
    d = pm.step(1.0, on_circle(mission, 0.0), peers)
    assert d.setting.members == (1, 2)  # sysid 3 is silent beyond the timeout
    d = pm.step(1.1, on_circle(mission, 0.0), [])
    assert d.setting.members == (1,) and d.flags & Flag.ALONE
    # In formation the radius is d0 / (2 sin(pi/N)) of the live team.
    pm.step(1.2, on_circle(mission, 0.0), [], Order(CommandCode.GO, 1))
    pm.phase = Phase.FORMATION
    d = pm.step(1.3, on_circle(mission, 0.0), [peer(mission, 2, 0.1, phase=3, epoch=1),
                                               peer(mission, 3, 0.2, phase=3, epoch=1)])
    assert d.setting.r0 == pytest.approx(30.0 / (2 * math.sin(math.pi / 3)))
    assert d.setting.constraint == (1, pytest.approx(math.pi / 2))


def test_decision_carries_the_team_the_controller_reuses(mission):
    """Members in sysid order, each where its state's age carries it; the polar state, p_m and
    live peers' positions the core reuses are exactly those of that team about that VL."""
    from onboard.agent.phases import extrapolated
    from onboard.law import coordination as co

    pm = in_phase1(mission, sysid=4)
    own = on_circle(mission, 0.2)
    peers = [peer(mission, 7, 0.5, age=0.3), peer(mission, 2, 2.0), peer(mission, 5, 4.0, age=0.0),
             peer(mission, 9, 1.0, phase=0, age=0.2)]  # live, in take-off: not a member
    d = pm.step(1.0, own, peers)
    assert d.setting.members == (2, 4, 5, 7)
    by_id = {p.sysid: p for p in peers}
    want = [own.pos[:2] if s == 4 else extrapolated(by_id[s])[:2] for s in d.setting.members]
    np.testing.assert_array_equal(d.team_pos, want)
    np.testing.assert_array_equal(d.team_vel, [own.vel[:2] if s == 4 else by_id[s].kin.vel[:2]
                                               for s in d.setting.members])
    pol = co.polar(d.team_pos - d.vl.pos, d.team_vel - d.vl.vel)
    assert d.cache is not None
    for got, ref in zip(d.cache.polar, pol, strict=True):
        np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(d.cache.order, co.order_parameters(pol[1], d.setting.M))
    K = co.pattern_gains(d.setting.M, mission.gains.K_pattern)
    assert d.potential == co.potential(pol[1], d.setting.M, K)
    np.testing.assert_array_equal(d.cache.peer_pos, [extrapolated(p) for p in peers])


@pytest.mark.parametrize("n", [3, 100])
def test_core_with_the_shared_values_equals_the_core_without(mission, n):
    """AgentCore.step hands accelerations the Decision's polar state and p_m, and anti-collision
    its peers' positions: the commands are those of recomputing them (a Decision without them)."""
    from dataclasses import replace

    from onboard.agent.core import AgentCore
    from onboard.agent.interface import OwnState
    from onboard.mission import Team

    m = replace(mission, team=Team(mission.team.name, tuple(range(1, n + 1))))
    th = np.sort(np.random.default_rng(n).uniform(0, 2 * math.pi, n))
    cores = [AgentCore(m, 1), AgentCore(m, 1)]
    bare = PhaseManager.step

    def without(self, *a, **k):
        return replace(bare(self, *a, **k), cache=None)

    for c in cores:
        c.manager.phase = Phase.WAIT
    cores[1].manager.step = without.__get__(cores[1].manager)
    alt = m.altitude_of(1)
    avoided = 0
    for i in range(30):
        t, th0 = 0.1 * i, 0.025 * i
        k = on_circle(m, th0, alt)
        own = OwnState(t=t, pos=k.pos, vel=k.vel, airspeed=15.0, mode=15, armed=True)
        # sysid 2 flies 6-15 m from us at our altitude, so that anti-collision acts.
        near = PeerState(2, on_circle(m, th0 + 0.175 + 0.075 * math.cos(0.3 * i), alt), 1, 0, 0, 0.1)
        peers = [near, *(peer(m, s + 1, th[s] + th0) for s in range(2, n))]
        a, b = (c.step(t, own, peers) for c in cores)
        assert a.decision.cache is not None and b.decision.cache is None
        np.testing.assert_allclose(a.acc, b.acc, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(a.avoid, b.avoid)
        assert a.command == b.command and a.actions == b.actions
        avoided += bool(np.any(a.avoid))
    assert avoided > 0
