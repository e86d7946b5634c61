"""The daemon's own decisions, pure: its telemetry, its operator, its peers' epochs and itself.

:class:`onboard.agent.core.AgentCore` flies the aircraft; the :class:`Supervisor` decides
around it what a companion beside an autopilot must decide for itself: when it no longer hears
its aircraft (and so must stop commanding and heartbeating it), when the position is not one
to fly on (LOITER), what the operator's commands mean for the core and the autopilot, which
command code its state carries, when the autopilot gets a heartbeat and the operator a status,
what its health bits say, what a second daemon on its sysid means, and what it leaves the
aircraft in when it stops or fails (``safety.on_stop``: LOITER or RTL).

Every method takes the time and the facts as arguments and returns what to do (actions for
the autopilot, events, whether to heartbeat, publish, stop); the state it keeps is its own
(when it last heartbeated, whether the telemetry is lost, ...). So the daemon
(onboard/adapters/daemon.py, real MAVLink and Zenoh, wall and autopilot clocks) and the
lockstep simulator (sitl/sim.py, simulated time for both) run this very code, and each of its
failsafes has a lockstep test (tests/sitl/test_sim_failsafes.py) beside its real-process one
(tests/onboard/adapters/test_onboard_failsafes.py).

Two clocks come in: ``wall`` (a steady wall clock: the telemetry's silence is measured on it,
since the autopilot's own clock is what stops when the link does) and ``steady`` (the
autopilot's time less its re-bases, which paces the heartbeats and the status so that they
follow the SITL's speed-up as in flight). The simulator passes its one simulated time for both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import StrEnum

from onboard.agent.core import Tick
from onboard.agent.interface import Action, OwnState, set_mode
from onboard.agent.phases import EventKind, Flag, Order, Phase
from onboard.mission import Mission, OnStop
from protocol.ardupilot import PlaneMode
from protocol.messages import CommandCode, EventCode, Health, OperatorCommand

# s (wall) without a tick after which no heartbeat goes to the autopilot: the controller is
# not flying it, so its GCS failsafe (FS_LONG_TIMEOUT) must be free to take over.
HEARTBEAT_TICK_S = 2.0
HEARTBEAT_FALLBACK_S = 5.0  # s (wall): the heartbeat that does not wait for the autopilot's clock
START_HEARTBEAT_S = 1.0  # s (wall) between heartbeats while starting (the clock is not known yet)
LOITER_RETRY_S = 2.0  # s (wall) between LOITERs asked for an invalid position (one may be lost)
STATUS_LOST_S = 1.0  # s (wall) between statuses while the telemetry is lost (no tick paces them)
TWIN_CHECK_S = 1.0  # s (wall) between looks for another daemon on our sysid
# Seqs (every message a daemon sends, about 11 a second) within which two twins cannot tell
# which started first: about 20 s. The two seqs are compared at one autopilot time (the
# states' stamp), to a few seqs, but each daemon starts counting at random below 64
# (onboard/adapters/peers.py), and two processes started together by hand, or at a speed-up
# (0.3 s of start-up is 3 s of autopilot time at 10x), count seconds apart; at 30 seqs the two
# sides of one pair fell either side of the line. Within it both stop: the cautious side.
TWIN_TIE_SEQ = 220
STOP_CONFIRM_S = 3.0  # s (wall) the stop mode is asked for until the autopilot confirms it
STOP_RESEND_S = 0.5  # s (wall) between two asks: a DO_SET_MODE may be lost, an ACK too

_GUIDED = int(PlaneMode.GUIDED)
_WAIT, _TRANSITION = int(Phase.WAIT), int(Phase.TRANSITION)
_ALONE = int(Flag.ALONE)  # an IntFlag operation costs a microsecond per tick
_STOP_MODES = {OnStop.LOITER: PlaneMode.LOITER, OnStop.RTL: PlaneMode.RTL}
_LOITER = set_mode(PlaneMode.LOITER)
_RTL = set_mode(PlaneMode.RTL)


class DaemonEvent(StrEnum):
    """What a supervisor's event is about (its text is for people; this is for code and tests)."""

    UP = "up"  # the daemon took its aircraft
    PREFLIGHT = "preflight"  # a preflight warning (a failsafe flown without, --allow-no-failsafe)
    TELEMETRY_LOST = "telemetry_lost"
    TELEMETRY_BACK = "telemetry_back"
    POSITION_INVALID = "position_invalid"  # LOITER asked
    OPERATOR = "operator"  # an operator command taken
    CLOCK_JUMP = "clock_jump"  # the autopilot's clock jumped (seen, not yet believed)
    CLOCK_REBASE = "clock_rebase"  # ... and held: re-based
    AGENT = "agent"  # the phase manager's event (onboard.agent.phases.EventKind)
    ALONE = "alone"  # every peer lost
    PEERS_BACK = "peers_back"
    TWIN_YIELD = "twin_yield"  # another daemon, started earlier, flies our sysid: this one stops
    TWIN_REPORT = "twin_report"  # another daemon, started later, publishes our sysid: it must stop
    TWIN_TIE = "twin_tie"  # another daemon, started at the same time: neither can tell, both stop
    STOPPING = "stopping"  # the stop mode asked for (signal or failure)


@dataclass(frozen=True, slots=True)
class Event:
    """One event for the operator and the log (its code and text are what goes on the wire)."""

    kind: DaemonEvent
    code: EventCode
    text: str


# The phase manager's events as published. Being left alone changes the law flown (alone, an
# agent holds or is its own VL), so it goes out as a phase change, as the phase changes do.
_AGENT_CODES = {EventKind.PHASE: EventCode.PHASE_CHANGE, EventKind.ALONE: EventCode.PHASE_CHANGE}


@dataclass(frozen=True, slots=True)
class Verdict:
    """What to do now. ``actions`` go to the autopilot in order (the core's first)."""

    actions: tuple[Action, ...] = ()
    events: tuple[Event, ...] = ()
    heartbeat: bool = False  # send our heartbeat to the autopilot (its GCS failsafe's feed)
    status: bool = False  # publish our Status to the operator
    publish_state: bool = False  # publish our state to the peers (only with a valid position)
    command: CommandCode = CommandCode.NONE  # the command code our state carries
    stop: bool = False  # end the daemon: the aircraft is not ours to fly


@dataclass(frozen=True, slots=True)
class Begin:
    """Before the core's step: the order it takes (None: no new operator command), and events."""

    order: Order | None = None
    events: tuple[Event, ...] = ()


@dataclass(frozen=True, slots=True)
class Stopping:
    """One step of handing the aircraft over as the daemon stops (:meth:`Supervisor.begin_stop`).

    ``done``: nothing more to ask; ``confirmed`` then says whether the autopilot reached
    ``mode`` (None: nothing was asked, the aircraft was not ours to hand over)."""

    actions: tuple[Action, ...] = ()
    events: tuple[Event, ...] = ()
    done: bool = False
    confirmed: bool | None = None
    mode: PlaneMode | None = None


_NOTHING = Verdict()
_NO_ORDER = Begin()
_NOT_OURS = Stopping(done=True)


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """The supervisor's settings: from the mission (:meth:`of`) and the daemon's schedules."""

    team: tuple[int, ...]  # the mission's sysids: an autopilot outside them gets no heartbeat
    telemetry_timeout: float = 2.0  # s (wall) of silence: lost (autopilot.telemetry_timeout)
    heartbeat_s: float = 1.0  # s of the autopilot's time between heartbeats while ticking
    status_s: float = 1.0  # s of the autopilot's time between statuses while ticking
    on_stop: OnStop = OnStop.LOITER  # safety.on_stop

    @classmethod
    def of(cls, mission: Mission, heartbeat_s: float = 1.0, status_s: float = 1.0) -> SupervisorConfig:
        return cls(mission.team.sysids, mission.autopilot.telemetry_timeout, heartbeat_s, status_s,
                   mission.safety.on_stop)

    @property
    def stop_mode(self) -> PlaneMode:
        """The mode the aircraft is left in when the daemon stops in flight."""
        return _STOP_MODES[self.on_stop]


@dataclass
class _Stop:
    mode: PlaneMode
    deadline: float  # wall
    resend: float  # wall: the next ask


def slot_distance(tick: Tick, own: OwnState) -> float | None:
    """|r - r0| of ``own`` about the VL of ``tick`` (the Status's slot distance); None before Phase 1."""
    d = tick.decision
    if d.phase < _WAIT:
        return None
    r = math.hypot(own.pos[0] - float(d.vl.pos[0]), own.pos[1] - float(d.vl.pos[1]))
    return abs(r - d.setting.r0)


class Supervisor:
    """One daemon's decisions around its core (module docstring). One per agent."""

    def __init__(self, cfg: SupervisorConfig, sysid: int = 0) -> None:
        self.cfg = cfg
        self.sysid = sysid  # known once the autopilot is heard (:meth:`started`)
        self.telemetry_lost = False
        self.telemetry_losses = 0
        self.alone = False
        self.passive = False  # another daemon flies our sysid: not a command, not a heartbeat more
        self.twin_seen = False
        self.twin_tie = False  # a twin started with us: this daemon stops (the stop mode), as does the other
        self.last: Tick | None = None  # the core's last tick, and the state it was given
        self.last_own: OwnState | None = None
        self.phases: list[list[float]] = []  # [phase, autopilot time] at each change
        self._rtl_requested = False
        self._last_hb_t = -math.inf  # steady
        self._last_hb_wall = -math.inf
        self._last_status_t = -math.inf  # steady
        self._last_status_wall = -math.inf
        self._last_loiter_wall = -math.inf
        self._last_tick_wall = -math.inf
        self._twin_checked = -math.inf
        self._stop: _Stop | None = None

    # ------------------------------------------------------------------ start-up
    def starting(self, wall: float, heard_sysid: int | None) -> bool:
        """Whether to heartbeat while the daemon starts (no tick yet): once a second, and not a
        word to an autopilot outside the team, since a heartbeat would arm its GCS failsafe."""
        if heard_sysid is None or heard_sysid not in self.cfg.team or wall - self._last_hb_wall < START_HEARTBEAT_S:
            return False
        self._last_hb_wall = wall
        return True

    def started(self, sysid: int, warnings: Sequence[str] = ()) -> tuple[Event, ...]:
        """The daemon has its aircraft (the preflight passed, with these warnings)."""
        self.sysid = sysid
        return (Event(DaemonEvent.UP, EventCode.INFO, f"vl-onboard up, sysid {sysid}"),
                *(Event(DaemonEvent.PREFLIGHT, EventCode.WARNING, w) for w in warnings))

    def yield_to_twin(self) -> None:
        """Another daemon already flies our sysid (heard before taking control): stand aside."""
        self.passive = True

    # ------------------------------------------------------------------ the tick
    def clock(self, jump: float | None, rebase: float | None) -> tuple[Event, ...]:
        """The autopilot's clock jumped (``jump`` s, seen) or was re-based (``rebase`` s, believed).

        Events only: the loop and its schedules run on the steady time, which neither moves."""
        if jump is None and rebase is None:
            return ()
        out = []
        if jump is not None:
            out.append(Event(DaemonEvent.CLOCK_JUMP, EventCode.WARNING, f"autopilot clock jumped {jump:+.0f} s"))
        if rebase is not None:
            out.append(Event(DaemonEvent.CLOCK_REBASE, EventCode.WARNING, f"clock re-based {rebase:+.0f} s"))
        return tuple(out)

    def begin_tick(self, commands: Sequence[OperatorCommand]) -> Begin:
        """A tick starts (the telemetry flows): the operator commands that advanced our epoch
        since the last tick, oldest first, become the core's order."""
        if not self.telemetry_lost and not commands:
            return _NO_ORDER
        events = []
        if self.telemetry_lost:
            self.telemetry_lost = False
            events.append(Event(DaemonEvent.TELEMETRY_BACK, EventCode.INFO, "telemetry back"))
        order = None
        if commands:
            c = commands[-1]  # each advanced the epoch: the last one is the operator's current will
            code = CommandCode(c.code)
            events.append(Event(DaemonEvent.OPERATOR, EventCode.INFO, f"operator {code.name.lower()} epoch {c.epoch}"))
            if code == CommandCode.GO:
                order = Order(CommandCode.GO, c.epoch)
            else:
                # The phase manager's part of both aborts is the same; the RTL is ours to ask.
                if code == CommandCode.ABORT_RTL:
                    self._rtl_requested = True
                order = Order(CommandCode.ABORT, c.epoch)
        return Begin(order, tuple(events))

    def end_tick(self, wall: float, steady: float, own: OwnState, tick: Tick,
                 epoch_seen: int = 0, command_seen: CommandCode = CommandCode.NONE) -> Verdict:
        """The core has stepped on ``own`` (``steady`` its time): what to send and publish.

        ``epoch_seen``/``command_seen``: the highest authenticated epoch the peer link has seen
        (from the operator or a peer's state) and its command, which our state carries once the
        core is in that epoch."""
        d = tick.decision
        actions = tick.actions
        events: list[Event] = []
        if self._rtl_requested:
            self._rtl_requested = False
            actions = (*actions, _RTL)
        if (not own.position_valid and own.mode == _GUIDED and d.phase >= _WAIT
                and wall - self._last_loiter_wall >= LOITER_RETRY_S):
            # GUIDED overrides fly on blind without a position; LOITER holds on the autopilot's own.
            self._last_loiter_wall = wall
            actions = (*actions, _LOITER)
            events.append(Event(DaemonEvent.POSITION_INVALID, EventCode.WARNING, "position invalid: LOITER"))
        self._last_tick_wall = wall
        self.last, self.last_own = tick, own
        phases = self.phases
        if not phases or phases[-1][0] != d.phase:
            phases.append([int(d.phase), round(own.t, 2)])
        for e in d.events:
            events.append(Event(DaemonEvent.AGENT, _AGENT_CODES.get(e.kind, EventCode.INFO), e))
        alone = bool(d.flags & _ALONE) and d.phase >= _WAIT
        if alone != self.alone:
            self.alone = alone
            events.append(Event(DaemonEvent.ALONE, EventCode.WARNING, "alone: flying as a team of one") if alone
                          else Event(DaemonEvent.PEERS_BACK, EventCode.INFO, "peers back"))
        heartbeat = steady - self._last_hb_t >= self.cfg.heartbeat_s
        if heartbeat:
            self._last_hb_t, self._last_hb_wall = steady, wall
        status = steady - self._last_status_t >= self.cfg.status_s
        if status:
            self._last_status_t, self._last_status_wall = steady, wall
        if epoch_seen == d.epoch:
            command = command_seen
        else:
            # Our epoch is one the link has not heard (a peer's, not yet seen by the link): say
            # what the phase implies.
            command = (CommandCode.GO if d.phase >= _TRANSITION else CommandCode.NONE if d.epoch == 0
                       else CommandCode.ABORT)
        return Verdict(actions, tuple(events), heartbeat, status, own.position_valid, command)

    def idle(self, wall: float, last_rx_wall: float | None) -> Verdict:
        """Between ticks, and whether or not the telemetry flows (``last_rx_wall``: when the
        autopilot was last heard, None never): the telemetry failsafe, the fallback heartbeat
        and the status while lost."""
        events: tuple[Event, ...] = ()
        if (last_rx_wall is not None and wall - last_rx_wall > self.cfg.telemetry_timeout
                and not self.telemetry_lost):
            self.telemetry_lost = True
            self.telemetry_losses += 1
            events = (Event(DaemonEvent.TELEMETRY_LOST, EventCode.WARNING, "telemetry lost: not commanding"),)
        heartbeat = (not self.telemetry_lost and wall - self._last_tick_wall <= HEARTBEAT_TICK_S
                     and wall - self._last_hb_wall >= HEARTBEAT_FALLBACK_S)
        if heartbeat:
            # Normally heartbeats follow the autopilot's clock (end_tick); this is the fallback.
            # Deaf, or not ticking (positions stopped while other messages flow), we stay
            # silent: heartbeats would hold off the GCS failsafe of an aircraft we no longer
            # control, leaving it on its last GUIDED overrides.
            self._last_hb_wall = wall
        status = self.telemetry_lost and wall - self._last_status_wall >= STATUS_LOST_S
        if status:
            self._last_status_wall = wall
        if not events and not heartbeat and not status:
            return _NOTHING
        return Verdict(events=events, heartbeat=heartbeat, status=status)

    # ------------------------------------------------------------------ the operator's view
    def health(self, armed: bool, heard: bool, position_valid: bool) -> Health:
        """The Status's health bits (``heard``: the autopilot was heard at all)."""
        h = Health(0)
        if armed:
            h |= Health.ARMED
        if heard and not self.telemetry_lost:
            h |= Health.TELEMETRY
        if position_valid:
            h |= Health.POSITION
        if self.last is not None and self.last.commanding and not self.telemetry_lost:
            h |= Health.COMMANDING
        if self.alone:
            h |= Health.ALONE
        if self.twin_seen:
            h |= Health.DUPLICATE
        return h

    def slot_distance(self) -> float | None:
        """|r - r0| at the last tick (the Status's), None before Phase 1."""
        if self.last is None or self.last_own is None:
            return None
        return slot_distance(self.last, self.last_own)

    # ------------------------------------------------------------------ another daemon on our sysid
    def twin_due(self, wall: float) -> bool:
        """Whether to look for a twin now (the look costs a lock and a scan of the link's log)."""
        if wall - self._twin_checked < TWIN_CHECK_S:
            return False
        self._twin_checked = wall
        return True

    def twin(self, other_seq: int | None, our_seq: int, commanding: bool = True) -> Verdict:
        """Another daemon publishes our sysid, its highest seq ``other_seq`` (None: none heard).

        Both count seqs up from their start, so the one with the lower seq started later: it
        stops commanding and exits without touching the aircraft, and the earlier flies on and
        tells the operator (Health.DUPLICATE). Started together (seqs within TWIN_TIE_SEQ) both
        stop, unless the other says it is not ``commanding`` (a daemon that refused at its
        start-up and only tells us). Decided once."""
        if other_seq is None or self.twin_seen:
            return _NOTHING
        self.twin_seen = True
        if commanding and abs(other_seq - our_seq) <= TWIN_TIE_SEQ:
            # Started together (both passed the start-up listen before either published): if
            # each took the other for the later, both would fly on. Both stop instead, leaving
            # the aircraft in the stop mode, or to its failsafe when no longer heartbeated.
            self.twin_tie = True
            return Verdict(events=(Event(DaemonEvent.TWIN_TIE, EventCode.WARNING,
                                         f"duplicate sysid {self.sysid}: another vl-onboard started with this one "
                                         f"(seq {other_seq}, ours {our_seq}): both stop"),),
                           stop=True)
        if other_seq > our_seq:
            self.passive = True
            return Verdict(events=(Event(DaemonEvent.TWIN_YIELD, EventCode.WARNING,
                                         f"duplicate sysid {self.sysid}: another vl-onboard started earlier "
                                         f"(seq {other_seq} > ours {our_seq}): this one stops commanding"),),
                           stop=True)
        return Verdict(events=(Event(DaemonEvent.TWIN_REPORT, EventCode.WARNING,
                                     f"duplicate sysid {self.sysid}: another vl-onboard publishes it "
                                     f"(seq {other_seq} < ours {our_seq}): it must stop; flying on"),))

    # ------------------------------------------------------------------ stopping
    def begin_stop(self, wall: float, mode: int | None) -> Stopping:
        """The daemon stops (a signal, an internal error): the aircraft is not left on our last
        setpoints, a heading hold that flies on for ever. If we fly it (GUIDED, ticked, not
        passive: a passive daemon's aircraft is another's, whom the stop mode would rob of it),
        ask for ``safety.on_stop``'s mode until the autopilot reports it, at most
        STOP_CONFIRM_S; call :meth:`stopping` with each new mode until ``done``."""
        if self.last is None or mode != _GUIDED or self.passive:
            return _NOT_OURS
        target = self.cfg.stop_mode
        self._stop = _Stop(target, wall + STOP_CONFIRM_S, wall)
        first = self.stopping(wall, mode)
        event = Event(DaemonEvent.STOPPING, EventCode.WARNING, f"daemon stopping: {target.name}")
        return replace(first, events=(event, *first.events))

    def stopping(self, wall: float, mode: int | None) -> Stopping:
        s = self._stop
        if s is None:
            return _NOT_OURS
        if mode == s.mode:
            self._stop = None
            return Stopping(done=True, confirmed=True, mode=s.mode)
        if wall >= s.deadline:
            self._stop = None
            return Stopping(done=True, confirmed=False, mode=s.mode)
        if wall >= s.resend:
            s.resend = wall + STOP_RESEND_S
            return Stopping(actions=(_RTL if s.mode == PlaneMode.RTL else _LOITER,), mode=s.mode)
        return Stopping(mode=s.mode)

