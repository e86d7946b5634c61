"""A daemon restarted in flight (pure core): not through Phase 0 again."""

from __future__ import annotations

import math

import pytest
from support import PAPER

from onboard.agent.core import AgentCore
from onboard.agent.interface import OwnState
from onboard.agent.phases import Kinematics, PeerState, Phase
from onboard.agent.takeoff import TakeoffState
from onboard.mission import load
from protocol.ardupilot import MavCmd, PlaneMode


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


def _own(m, t: float, mode: int) -> OwnState:
    # Airborne 120 m east of the waiting circle's centre, in its layer, heading north at 15 m/s.
    c = m.waiting.center
    return OwnState(t=t, pos=(c.east + 120.0, c.north, m.altitude_of(1)), vel=(0.0, 15.0, 0.0),
                    airspeed=15.0, mode=mode, armed=True)


def _peer(m, sysid: int, phase: int, epoch: int, team: int | None = None) -> PeerState:
    c = m.waiting.center
    a = 2.0 * math.pi * sysid / 3
    pos = (c.east + m.waiting.R0 * math.cos(a), c.north + m.waiting.R0 * math.sin(a), m.altitude_of(sysid))
    return PeerState(sysid, Kinematics(pos, (-15.0 * math.sin(a), 15.0 * math.cos(a), 0.0)), phase, epoch, 0, 0.1,
                     team, None if team is None else 0b111)


def _mode(a) -> int | None:
    """The mode a DO_SET_MODE asks for (None: another action)."""
    return int(a.params[1]) if getattr(a, "command", None) == MavCmd.DO_SET_MODE else None


def test_restarted_in_flight_with_the_team_in_phase_3_it_takes_guided_and_the_teams_phase(mission):
    core = AgentCore(mission, 1)
    peers = [_peer(mission, 2, Phase.FORMATION, 2), _peer(mission, 3, Phase.FORMATION, 2)]
    mode, sent = PlaneMode.LOITER, []
    for i in range(30):
        tick = core.step(100.0 + 0.1 * i, _own(mission, 100.0 + 0.1 * i, mode), peers)
        sent += tick.actions
        if any(_mode(a) == PlaneMode.GUIDED for a in tick.actions):
            mode = PlaneMode.GUIDED  # the autopilot takes it
    assert core.sequencer.state == TakeoffState.DONE
    assert core.manager.phase == Phase.FORMATION and core.manager.epoch == 2
    cmds = [int(getattr(a, "command", -1)) for a in sent]
    assert MavCmd.DO_REPOSITION not in cmds and MavCmd.COMPONENT_ARM_DISARM not in cmds
    assert sum(_mode(a) == PlaneMode.GUIDED for a in sent) == 1


def test_restarted_in_flight_alone_it_waits_for_the_team_then_flies_to_wp0(mission):
    core = AgentCore(mission, 1)
    first_reposition = None
    for i in range(60):
        t = 100.0 + 0.1 * i
        tick = core.step(t, _own(mission, t, PlaneMode.LOITER), [])
        if first_reposition is None and any(getattr(a, "command", None) == MavCmd.DO_REPOSITION for a in tick.actions):
            first_reposition = t - 100.0
    # Nobody heard within rejoin_wait_s: the WP0 leg, as after a take-off, and no arming.
    assert first_reposition is not None
    assert core.sequencer.rejoin_wait_s - 0.15 <= first_reposition <= core.sequencer.rejoin_wait_s + 0.15
    assert core.manager.phase == Phase.TAKEOFF


def test_on_the_ground_the_take_off_starts_at_once(mission):
    core = AgentCore(mission, 1)
    c = mission.waiting.center
    own = OwnState(t=0.0, pos=(c.east, c.north - 300.0, 0.0), vel=(0.0, 0.0, 0.0), airspeed=0.0,
                   mode=PlaneMode.MANUAL, armed=False, flying=False)
    tick = core.step(0.0, own, [])
    assert core.sequencer.state == TakeoffState.TAKEOFF
    assert any(_mode(a) == PlaneMode.TAKEOFF for a in tick.actions)


@pytest.mark.parametrize("team_mask,n_flown", [(0b111, 3), (0b110, 1)])
def test_restarted_in_flight_it_rejoins_the_team_that_still_holds_it(mission, team_mask, n_flown):
    """Its peers still count it (a ghost within the hold-off): it flies in their formation at
    once. Dropped by them (or a joiner, never in their team): it holds outside it, alone."""
    core = AgentCore(mission, 1)
    peers = [_peer(mission, s, Phase.FORMATION, 2, team_mask) for s in (2, 3)]
    mode = PlaneMode.LOITER
    slot = _peer(mission, 1, Phase.FORMATION, 2).kin  # where it flew in the formation
    for i in range(30):
        t = 100.0 + 0.1 * i
        own = OwnState(t=t, pos=slot.pos, vel=slot.vel, airspeed=15.0, mode=mode, armed=True)
        tick = core.step(t, own, peers)
        if any(_mode(a) == PlaneMode.GUIDED for a in tick.actions):
            mode = PlaneMode.GUIDED
    d = tick.decision
    assert core.manager.phase == Phase.FORMATION and core.manager.epoch == 2
    assert n_flown == d.setting.N
    assert d.setting.holding == (n_flown == 1)
