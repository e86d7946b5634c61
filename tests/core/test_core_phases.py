"""The phase manager as a pure state machine: commands, epochs, adoption, membership."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from onboard.mission import load
from onboard.phases import CommandKind, Flag, Kinematics, OperatorCommand, PeerState, Phase, PhaseManager

PAPER = Path(__file__).resolve().parents[2] / "examples" / "paper.toml"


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
    d = pm.step(1.0, on_circle(mission, 0.0), [], OperatorCommand(CommandKind.GO, 1))
    assert (d.phase, d.epoch, d.setting.M) == (Phase.TRANSITION, 1, 1)
    stale = pm.step(1.1, on_circle(mission, 0.0), [], OperatorCommand(CommandKind.ABORT, 1))
    assert stale.phase == Phase.TRANSITION  # same epoch: ignored, replays cannot move it
    d = pm.step(1.2, on_circle(mission, 0.0), [], OperatorCommand(CommandKind.ABORT, 2))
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
    pm.step(1.2, on_circle(mission, 0.0), [], OperatorCommand(CommandKind.GO, 1))
    pm.phase = Phase.FORMATION
    d = pm.step(1.3, on_circle(mission, 0.0), [peer(mission, 2, 0.1, phase=3, epoch=1),
                                               peer(mission, 3, 0.2, phase=3, epoch=1)])
    assert d.setting.r0 == pytest.approx(30.0 / (2 * math.sin(math.pi / 3)))
    assert d.setting.constraint == (1, pytest.approx(math.pi / 2))
