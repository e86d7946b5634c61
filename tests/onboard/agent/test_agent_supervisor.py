"""The supervisor alone (onboard/agent/supervisor.py): times and facts in, verdicts out.

The ticks are the real core's (its phase set by hand where a test needs one); no clock, no IO.
The same decisions in flight, in lockstep: tests/sitl/test_sim_failsafes.py; with a real
daemon and stub: tests/onboard/adapters/test_onboard_failsafes.py.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
from support import PAPER

from onboard.agent.core import AgentCore, Tick
from onboard.agent.interface import OwnState, set_mode
from onboard.agent.phases import AgentEvent, EventKind, Flag, Phase
from onboard.agent.supervisor import (
    HEARTBEAT_FALLBACK_S,
    STOP_CONFIRM_S,
    TWIN_TIE_SEQ,
    DaemonEvent,
    Supervisor,
    SupervisorConfig,
)
from onboard.mission import Mission, OnStop, load
from protocol.ardupilot import PlaneMode
from protocol.messages import CommandCode, EventCode, Health, OperatorCommand

LOITER, RTL = set_mode(PlaneMode.LOITER), set_mode(PlaneMode.RTL)


@pytest.fixture(scope="module")
def mission() -> Mission:
    return load(PAPER)


@pytest.fixture(scope="module")
def tick0(mission: Mission) -> Tick:
    """A real tick of the core (Phase 0, nothing commanded), to dress up per test."""
    return AgentCore(mission, 1).step(0.0, own(), [])


def own(mode: int = PlaneMode.GUIDED, valid: bool = True, t: float = 1_700_000_000.0) -> OwnState:
    return OwnState(t=t, pos=(0.0, 0.0, 60.0), vel=(0.0, 15.0, 0.0), airspeed=15.0, mode=int(mode), armed=True,
                    position_valid=valid)


def at(tick: Tick, phase: int = Phase.WAIT, epoch: int = 0, flags: int = 0, events: tuple = (),
       commanding: bool = True) -> Tick:
    d = replace(tick.decision, phase=int(phase), epoch=epoch, flags=flags, events=list(events))
    return replace(tick, decision=d, actions=(), commanding=commanding)


def sup(mission: Mission, **cfg: object) -> Supervisor:
    return Supervisor(replace(SupervisorConfig.of(mission), **cfg), 1)


def cmd(code: CommandCode, epoch: int) -> OperatorCommand:
    return OperatorCommand(255, code, epoch, epoch, 0)


def test_the_config_comes_from_the_mission(mission: Mission) -> None:
    c = SupervisorConfig.of(mission, heartbeat_s=0.5)
    assert (c.team, c.telemetry_timeout, c.heartbeat_s, c.on_stop) == ((1, 2, 3), 2.0, 0.5, OnStop.LOITER)
    assert c.stop_mode == PlaneMode.LOITER
    rtl = replace(mission, safety=replace(mission.safety, on_stop=OnStop.RTL))
    assert SupervisorConfig.of(rtl).stop_mode == PlaneMode.RTL


def test_heartbeats_and_statuses_follow_the_autopilots_clock_not_the_wall(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    t = at(tick0)
    beats, statuses = [], []
    for i in range(31):  # 3 s of the autopilot's time, in 30 s of wall (a SITL at 0.1x)
        v = s.end_tick(wall=10.0 * i, steady=100.0 + 0.1 * i, own=own(), tick=t)
        if v.heartbeat:
            beats.append(round(0.1 * i, 1))
        if v.status:
            statuses.append(round(0.1 * i, 1))
    assert beats == [0.0, 1.0, 2.0, 3.0] and statuses == beats


def test_telemetry_loss_stops_the_heartbeats_then_comes_back(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    s.end_tick(100.0, 5.0, own(), at(tick0))  # the last tick: heard at 100.0
    assert s.idle(102.0, 100.0).events == ()  # telemetry_timeout = 2 s: not yet
    v = s.idle(102.05, 100.0)
    assert [e.kind for e in v.events] == [DaemonEvent.TELEMETRY_LOST] and v.events[0].code == EventCode.WARNING
    assert v.events[0].text == "telemetry lost: not commanding" and s.telemetry_losses == 1
    # Lost: a status each wall second (no tick paces them), never a heartbeat, the event once.
    out = [s.idle(102.05 + 0.25 * i, 100.0) for i in range(1, 41)]
    assert not any(v.heartbeat or v.events for v in out)
    assert sum(v.status for v in out) == 10
    assert not s.health(True, True, True) & Health.TELEMETRY
    b = s.begin_tick([])
    assert [e.text for e in b.events] == ["telemetry back"] and b.order is None and not s.telemetry_lost
    assert s.health(True, True, True) & Health.TELEMETRY and s.telemetry_losses == 1


def test_the_fallback_heartbeat_goes_only_while_ticking(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    s.end_tick(0.0, 50.0, own(), at(tick0))  # heartbeat at wall 0; the autopilot's clock then stands still
    for w in (1.0, 2.0, 3.0, 4.0, 4.9):
        assert not s.end_tick(w, 50.0, own(), at(tick0)).heartbeat
        assert not s.idle(w, w).heartbeat
    assert s.idle(HEARTBEAT_FALLBACK_S, HEARTBEAT_FALLBACK_S - 0.1).heartbeat  # ticked 0.1 s ago
    # Positions stop (other messages still flow, so the telemetry is not lost): 2 s on, silence.
    assert not any(s.idle(4.9 + 0.5 * i, 4.9 + 0.5 * i).heartbeat for i in range(5, 40))


def test_a_position_invalid_in_guided_asks_for_loiter_every_2_s(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    bad = own(valid=False)
    v = s.end_tick(10.0, 10.0, bad, at(tick0, Phase.FORMATION))
    assert v.actions == (LOITER,) and [e.text for e in v.events] == ["position invalid: LOITER"]
    assert not v.publish_state  # a state without a position is not one to send
    assert s.end_tick(11.9, 11.9, bad, at(tick0, Phase.FORMATION)).actions == ()
    assert s.end_tick(12.0, 12.0, bad, at(tick0, Phase.FORMATION)).actions == (LOITER,)
    # Not ours to take: Phase 0 (the autopilot's take-off), or a mode already left.
    assert sup(mission).end_tick(10.0, 10.0, bad, at(tick0, Phase.TAKEOFF)).actions == ()
    assert sup(mission).end_tick(10.0, 10.0, own(PlaneMode.LOITER, valid=False), at(tick0)).actions == ()
    assert sup(mission).end_tick(10.0, 10.0, own(), at(tick0)).publish_state


def test_operator_commands_become_orders_and_abort_rtl_an_rtl(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    assert s.begin_tick([]).order is None
    b = s.begin_tick([cmd(CommandCode.GO, 1)])
    assert b.order is not None and (b.order.code, b.order.epoch) == (CommandCode.GO, 1)
    assert [e.text for e in b.events] == ["operator go epoch 1"]
    assert s.end_tick(1.0, 1.0, own(), at(tick0, Phase.TRANSITION, 1)).actions == ()
    # The last command is the operator's current will; ABORT_RTL is the phase manager's ABORT
    # plus an RTL of ours, asked once.
    b = s.begin_tick([cmd(CommandCode.GO, 2), cmd(CommandCode.ABORT_RTL, 3)])
    assert b.order is not None and (b.order.code, b.order.epoch) == (CommandCode.ABORT, 3)
    assert [e.text for e in b.events] == ["operator abort_rtl epoch 3"]
    assert s.end_tick(2.0, 2.0, own(), at(tick0, Phase.WAIT, 3)).actions == (RTL,)
    assert s.end_tick(2.1, 2.1, own(PlaneMode.RTL), at(tick0, Phase.WAIT, 3)).actions == ()
    b = s.begin_tick([cmd(CommandCode.ABORT, 4)])
    assert b.order is not None and b.order.code == CommandCode.ABORT
    assert s.end_tick(3.0, 3.0, own(), at(tick0, Phase.WAIT, 4)).actions == ()


@pytest.mark.parametrize(("phase", "epoch", "seen", "expected"), [
    (Phase.TRANSITION, 3, (3, CommandCode.ABORT_RTL), CommandCode.ABORT_RTL),  # the link's, in our epoch
    (Phase.FORMATION, 3, (2, CommandCode.ABORT), CommandCode.GO),  # a peer's epoch the link has not seen
    (Phase.WAIT, 3, (2, CommandCode.GO), CommandCode.ABORT),
    (Phase.WAIT, 0, (2, CommandCode.GO), CommandCode.NONE),
])
def test_the_states_command_code(mission: Mission, tick0: Tick, phase: int, epoch: int,
                                 seen: tuple[int, CommandCode], expected: CommandCode) -> None:
    assert sup(mission).end_tick(0.0, 0.0, own(), at(tick0, phase, epoch), *seen).command == expected


def test_agent_events_go_out_with_their_codes_and_alone_once(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    phase = AgentEvent(EventKind.PHASE, "phase 1 -> 2: go (epoch 1) from operator")
    wp = AgentEvent(EventKind.WAYPOINT, "waypoint 1")
    v = s.end_tick(0.0, 0.0, own(), at(tick0, events=(phase, wp)))
    assert [(e.kind, e.code, e.text) for e in v.events] == [
        (DaemonEvent.AGENT, EventCode.PHASE_CHANGE, phase), (DaemonEvent.AGENT, EventCode.INFO, wp)]
    alone = at(tick0, Phase.FORMATION, flags=int(Flag.ALONE))
    assert [e.text for e in s.end_tick(0.1, 0.1, own(), alone).events] == ["alone: flying as a team of one"]
    assert s.end_tick(0.2, 0.2, own(), alone).events == () and s.health(True, True, True) & Health.ALONE
    assert [e.text for e in s.end_tick(0.3, 0.3, own(), at(tick0)).events] == ["peers back"]
    # Alone in Phase 0 is no news: the take-off is flown alone anyway.
    assert sup(mission).end_tick(0.0, 0.0, own(), at(tick0, Phase.TAKEOFF, flags=int(Flag.ALONE))).events == ()
    assert s.phases == [[1, 1_700_000_000.0], [3, 1_700_000_000.0], [1, 1_700_000_000.0]]


def test_health_bits(mission: Mission, tick0: Tick) -> None:
    s = sup(mission)
    assert s.health(False, False, False) == Health(0)
    s.end_tick(0.0, 0.0, own(), at(tick0, commanding=True))
    assert s.health(True, True, True) == Health.ARMED | Health.TELEMETRY | Health.POSITION | Health.COMMANDING
    s.end_tick(0.1, 0.1, own(), at(tick0, commanding=False))
    assert s.health(True, True, False) == Health.ARMED | Health.TELEMETRY
    s.twin(9, 900)
    assert s.health(False, True, True) & Health.DUPLICATE


def test_the_later_of_two_twins_stops_and_the_earlier_reports_once(mission: Mission) -> None:
    earlier, later = sup(mission), sup(mission)
    assert later.twin(None, 5).events == () and not later.twin_seen
    v = later.twin(900, 40)  # its seq is the lower: it started later
    assert v.stop and later.passive and "this one stops commanding" in v.events[0].text
    assert later.twin(901, 41).events == ()  # decided once
    v = earlier.twin(40, 900)
    assert not v.stop and not earlier.passive and v.events[0].kind == DaemonEvent.TWIN_REPORT
    s = sup(mission)
    assert [s.twin_due(w) for w in (0.0, 0.5, 0.99, 1.0, 1.5, 2.0)] == [True, False, False, True, False, True]


@pytest.mark.parametrize("other,ours", [(130, 100), (100, 130), (100, 100)])
def test_twins_started_together_both_stop(mission: Mission, other: int, ours: int) -> None:
    """Within TWIN_TIE_SEQ neither can tell which started first: whichever way the seqs lean,
    both stop (the stop mode, not passive), so that two never fly on side by side."""
    s = sup(mission)
    v = s.twin(other, ours)
    assert v.stop and s.twin_tie and not s.passive
    assert [e.kind for e in v.events] == [DaemonEvent.TWIN_TIE] and "both stop" in v.events[0].text
    assert sup(mission).twin(ours + TWIN_TIE_SEQ + 1, ours).events[0].kind == DaemonEvent.TWIN_YIELD
    # A twin that refused at its start-up, only telling us (its states hold): we fly on.
    s = sup(mission)
    v = s.twin(other, ours, commanding=False)
    assert not s.twin_tie and v.events[0].kind == (DaemonEvent.TWIN_YIELD if other > ours else DaemonEvent.TWIN_REPORT)


def test_no_heartbeat_to_an_autopilot_outside_the_team_while_starting(mission: Mission) -> None:
    s = sup(mission)
    assert not s.starting(0.0, None) and not s.starting(0.0, 7)
    assert [s.starting(0.25 * i, 2) for i in range(9)] == [True, False, False, False] * 2 + [True]
    ev = s.started(2, ["UNSAFE: FS_GCS_ENABL = 0"])
    assert [(e.kind, e.text) for e in ev] == [(DaemonEvent.UP, "vl-onboard up, sysid 2"),
                                              (DaemonEvent.PREFLIGHT, "UNSAFE: FS_GCS_ENABL = 0")]


def test_clock_notices_are_events(mission: Mission) -> None:
    s = sup(mission)
    assert s.clock(None, None) == ()
    assert [e.text for e in s.clock(86400.0, None)] == ["autopilot clock jumped +86400 s"]
    assert [(e.kind, e.text) for e in s.clock(None, -3600.0)] == [(DaemonEvent.CLOCK_REBASE, "clock re-based -3600 s")]


@pytest.mark.parametrize(("on_stop", "mode"), [(OnStop.LOITER, PlaneMode.LOITER), (OnStop.RTL, PlaneMode.RTL)])
def test_the_stop_asks_for_the_missions_mode_until_confirmed(mission: Mission, tick0: Tick, on_stop: OnStop,
                                                             mode: PlaneMode) -> None:
    s = sup(mission, on_stop=on_stop)
    s.end_tick(0.0, 0.0, own(), at(tick0))
    first = s.begin_stop(100.0, PlaneMode.GUIDED)
    assert first.actions == (set_mode(mode),) and not first.done
    assert [e.text for e in first.events] == [f"daemon stopping: {mode.name}"]
    # Asked again every 0.5 s while the autopilot does not report it...
    asks = [t for t in (100.1, 100.4, 100.5, 100.6, 101.0, 101.2) if s.stopping(t, PlaneMode.GUIDED).actions]
    assert asks == [100.5, 101.0]
    # ...and done once it does.
    done = s.stopping(101.3, mode)
    assert done.done and done.confirmed and done.actions == ()


def test_the_stop_gives_up_after_3_s_and_asks_nothing_of_an_aircraft_not_ours(mission: Mission,
                                                                             tick0: Tick) -> None:
    s = sup(mission)
    s.end_tick(0.0, 0.0, own(), at(tick0))
    s.begin_stop(0.0, PlaneMode.GUIDED)
    asks = 1
    t = 0.0
    while True:
        t = round(t + 0.05, 2)
        st = s.stopping(t, PlaneMode.GUIDED)
        asks += len(st.actions)
        if st.done:
            break
    assert t == STOP_CONFIRM_S and st.confirmed is False and st.mode == PlaneMode.LOITER and asks == 6
    assert sup(mission).begin_stop(0.0, PlaneMode.GUIDED).done  # never ticked: not flown by us
    s = sup(mission)
    s.end_tick(0.0, 0.0, own(), at(tick0))
    assert s.begin_stop(0.0, PlaneMode.RTL) == s.begin_stop(0.0, PlaneMode.AUTO)  # a pilot's or failsafe's mode
    assert s.begin_stop(0.0, PlaneMode.RTL).actions == () and s.begin_stop(0.0, PlaneMode.RTL).confirmed is None
    s.yield_to_twin()  # passive: the aircraft is the other daemon's
    assert s.begin_stop(0.0, PlaneMode.GUIDED).actions == ()
