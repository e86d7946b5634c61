"""The lockstep simulator: the stub's vehicles + the daemon's core per agent + an in-memory bus.

No sockets and no wall clock: every 0.1 s of simulated time each vehicle is advanced, each
agent's ``AgentCore.step`` (the very code ``vl-onboard`` runs) is called with its telemetry and
its peers' states as delivered by a bus with latency, jitter and loss, and the MAVLink commands
it returns go to its autopilot's ``handle_command``. Deterministic for a seed.

Around each core runs the daemon's :class:`onboard.agent.supervisor.Supervisor`, as in
``vl-onboard``: its heartbeats go to the autopilot's ``gcs_heartbeat`` (whose GCS failsafe is
set as the daemon's preflight requires, :data:`FAILSAFE_PARAMS`), its mode changes to
``handle_command``, its events to the record. :attr:`SimConfig.faults` injects what the daemon
meets on its side (:class:`sitl.faults.DaemonFault`): a telemetry loss, a GPS loss, a crash, a
kill, a clock jump, an operator's abort to RTL.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from onboard.adapters.telemetry import CLOCK_CONFIRM_S
from onboard.agent.core import AgentCore, Tick
from onboard.agent.interface import Action, AttitudeTarget, OwnState
from onboard.agent.membership import Rules
from onboard.agent.phases import Flag, Kinematics, PeerState, PeerTable
from onboard.agent.supervisor import DaemonEvent, Event, Stopping, Supervisor, SupervisorConfig
from onboard.mission import Mission, Team
from protocol.epochs import fresh_epoch
from protocol.messages import CommandCode, OperatorCommand
from protocol.readiness import ready_for_go
from sitl.autopilot import Autopilot
from sitl.faults import DaemonFault, DaemonFaultKind
from sitl.links import LinkPlan
from sitl.model import AIRFRAMES, wind_components
from sitl.report import FlightRecord

TICK = 0.1  # s, the daemon's 10 Hz loop
_EPS = 1e-6  # s: simulated times are sums of ticks, compared to within this
GCS_SYSID = 255  # the daemon's --gcs-sysid (default), the stub's MAV_GCS_SYSID (default)
# The GCS failsafe as the daemon's preflight requires it (onboard/agent/preflight.py): a daemon
# that stops heartbeating leaves its aircraft to the autopilot's RTL FS_LONG_TIMEOUT later.
FAILSAFE_PARAMS = {"FS_GCS_ENABL": 1.0, "FS_LONG_ACTN": 1.0, "FS_LONG_TIMEOUT": 5.0}




@dataclass(frozen=True, slots=True)
class SimConfig:
    n: int = 3
    seed: int = 0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    gps_noise: float = 0.0
    wind: tuple[float, float] = (0.0, 0.0)  # speed m/s, direction from (deg)
    kills: tuple[tuple[int, float], ...] = ()  # (sysid, t)
    joins: tuple[tuple[int, float], ...] = ()  # (sysid, boot time)
    auto_go: bool = True
    abort_in_phase: int | None = None  # the operator aborts once, 10 s after the team entered this phase
    max_time: float = 1500.0
    tail_s: float = 10.0  # flown after the route is complete
    hold_s: float = 120.0  # flown with every live agent alone and holding (safety.lone = "hold")
    # A name of sitl/model.py AIRFRAMES. "calm" (the stub fitted to ArduPlane SITL without its TECS
    # porpoising) unless told: the lockstep tests judge the laws on it; `vl-sitl sim` flies
    # "arduplane" (the porpoising too, a formation as loose as ArduPlane's) unless told.
    airframe: str = "calm"
    links: LinkPlan = field(default_factory=LinkPlan)  # the peer bus's link faults (sitl/links.py)
    membership: Rules | None = None  # the agreed-team rules (onboard/agent/membership.py); None: the default
    faults: tuple[DaemonFault, ...] = ()  # the daemon-side faults (sitl/faults.py)


@dataclass(eq=False)
class _Inbox:
    """The inbox of every agent in ``readers``, which have all received the same messages.

    Each reader's own inbox is ``msgs`` without its own sysid: under it are what the other
    readers received from it, which its core ignores as it ignores its own state. A delivery to
    only some of the readers splits them into two inboxes. Without loss or jitter every live
    agent receives every message at once, and all of them read one inbox.
    """

    readers: frozenset[int]
    msgs: dict[int, tuple[float, PeerState]] = field(default_factory=dict)  # sender -> (t_sent, state)
    # (a receiver set, whether all the readers are in it): the last one asked, to ask it once.
    fits: tuple[frozenset[int] | None, bool] = (None, False)


class Daemon(IntEnum):
    """Where an agent's daemon is (its vehicle may fly on without it)."""

    UP = 0
    STOPPING = 1  # crashed: asking for the stop mode (safety.on_stop) until confirmed
    GONE = 2  # exited or killed: no tick, no heartbeat


@dataclass
class _Agent:
    sysid: int
    ap: Autopilot
    core: AgentCore
    sup: Supervisor
    boot: float
    box: _Inbox
    killed_at: float | None = None  # the vehicle lost (SimConfig.kills)
    last: Tick | None = None
    commands: list[OperatorCommand] = field(default_factory=list)  # the operator's, for the next tick
    daemon: Daemon = Daemon.UP
    deaf: bool = False  # its autopilot link is cut (DaemonFaultKind.TELEMETRY_LOSS)
    last_rx: float | None = None  # when it last heard its autopilot
    # The highest epoch its peer link has seen from the operator, and its command.
    epoch_seen: int = 0
    command_seen: CommandCode = CommandCode.NONE
    # The autopilot's UNIX clock as the daemon's telemetry believes it: the offset (s) from the
    # simulated time, and a jump seen but not yet believed (offset, since).
    clock_offset: float = 0.0
    clock_pending: tuple[float, float] | None = None

    def alive(self, now: float) -> bool:
        """The vehicle exists (booted and not lost), with or without its daemon."""
        return now >= self.boot and self.killed_at is None

    def flown(self, now: float) -> bool:
        """The vehicle exists and its daemon runs (heard or not)."""
        return self.daemon is Daemon.UP and now >= self.boot and self.killed_at is None

    @property
    def inbox(self) -> dict[int, tuple[float, PeerState]]:
        """What this agent has received: sender -> (t_sent, state)."""
        return {s: msg for s, msg in self.box.msgs.items() if s != self.sysid}


def _aged(cache: dict[int, PeerState], msg: tuple[float, PeerState], now: float) -> PeerState:
    """The state of ``msg`` as received at ``now``, kept in ``cache`` for the other receivers."""
    t_sent, s = msg
    q = cache[id(msg)] = PeerState(s.sysid, s.kin, s.phase, s.epoch, s.flags, now - t_sent, s.team, s.heard)
    return q


def team_mission(mission: Mission, n: int) -> Mission:
    """The mission for a team of n: its own sysids if it lists n, else sysids 1..n."""
    if n == mission.team.n:
        return mission
    return replace(mission, team=Team(mission.team.name, tuple(range(1, n + 1))))


class Simulation:
    """Runs one mission in lockstep. ``run()`` returns the flight record."""

    def __init__(self, mission: Mission, cfg: SimConfig) -> None:
        self.cfg = cfg
        self.mission = team_mission(mission, cfg.n)
        m = self.mission
        self.rng = np.random.default_rng(cfg.seed)
        wind_ne = wind_components(*cfg.wind) if cfg.wind[0] else (0.0, 0.0)
        joins = dict(cfg.joins)
        self.agents: list[_Agent] = []
        box = _Inbox(frozenset(m.team.sysids))
        self._boxes = [box]
        wp0 = m.waiting.wp0
        for i, sysid in enumerate(m.team.sysids):
            boot = joins.get(sysid, 0.0)
            # A line of aircraft on the field south of WP0, 40 m apart, facing north.
            offset_e = wp0.east + 40.0 * (i - (m.team.n - 1) / 2)
            offset_n = wp0.north - 250.0
            ap = Autopilot(
                sysid, (m.origin.lat, m.origin.lon, m.origin.alt), heading_deg=0.0,
                offset_ne=(offset_n, offset_e), wind_ne=wind_ne, gps_sigma=cfg.gps_noise,
                seed=cfg.seed * 1000 + sysid, boot_time=boot,
                params={
                    "AIRSPEED_MIN": m.envelope.airspeed_min, "AIRSPEED_MAX": m.envelope.airspeed_max,
                    "ROLL_LIMIT_DEG": m.envelope.max_bank_deg, "TKOFF_ALT": m.altitude_of(sysid),
                    "AIRSPEED_CRUISE": m.V0, **FAILSAFE_PARAMS,
                },
                model=AIRFRAMES[cfg.airframe](),
            )
            core = AgentCore(m, sysid)
            if cfg.membership is not None:
                core.manager.rules = cfg.membership
            sup = Supervisor(SupervisorConfig.of(m), sysid)
            self.agents.append(_Agent(sysid, ap, core, sup, boot, box))
        self._by_sysid = {a.sysid: a for a in self.agents}
        self._alive_ids: frozenset[int] = frozenset()
        self.kills = dict(cfg.kills)
        self.record = FlightRecord(m, cfg.n)
        self.record.link_faults = cfg.links.windows()
        # (delivery time, seq, sender, receivers' sysids, (t_sent, state)), a heap
        self._bus: list[tuple[float, int, int, frozenset[int], tuple[float, PeerState]]] = []
        self._seq = 0
        self.go_epoch: int | None = None
        self._abort_due: float | None = None
        self.aborted_at: float | None = None
        self._cmd_seq = 0
        for f in cfg.faults:
            if f.sysid and f.sysid not in self._by_sysid:
                raise ValueError(f"{f.kind} names sysid {f.sysid}, not in the team {list(m.team.sysids)}")
        # Each fault's start in simulated time, once known (a start after a phase is known then).
        self._fault_start: list[float | None] = [None if f.phase is not None else f.at for f in cfg.faults]
        self._fired: set[int] = set()  # the instant faults (crash, kill, abort) done

    # ------------------------------------------------------------------ the loop
    def run(self) -> FlightRecord:
        m = self.mission
        cfg = self.cfg
        steps = int(cfg.max_time / TICK)
        done_at: float | None = None
        held_at: float | None = None
        for i in range(1, steps + 1):
            now = i * TICK
            for a in self.agents:
                if a.killed_at is None and a.sysid in self.kills and now >= self.kills[a.sysid]:
                    a.killed_at = now
                    a.ap.crashed = True
                    self.record.event(now, a.sysid, "lost (killed)")
                a.ap.advance_to(now)
            if cfg.faults:
                self._apply_faults(now)
            self.record.truth(now, self.agents)
            self._deliver(now)
            # States are published with age 0: their age is the time since they were sent. A
            # message reaches every receiver as the same object, so it is aged once per tick, and
            # the agents reading one inbox are handed one list of states.
            aged: dict[int, PeerState] = {}
            get = aged.get
            timeout = m.peers.timeout
            tables: dict[int, PeerTable] = {}
            alive = [a for a in self.agents if a.alive(now)]
            ids = frozenset(a.sysid for a in alive)
            if ids != self._alive_ids:
                self._alive_ids = ids  # the same set object while nobody joins or leaves
            for a in alive:
                if a.daemon is not Daemon.UP or a.deaf:
                    self._silent(a, now)
                    continue
                own = self._own(a, now)
                a.last_rx = now
                peers = tables.get(id(a.box))
                if peers is None:
                    peers = tables[id(a.box)] = PeerTable(
                        get(id(msg)) or _aged(aged, msg, now) for msg in a.box.msgs.values()
                        if now - msg[0] <= timeout
                    )
                # The daemon's _tick: the supervisor around the core, both on simulated time.
                sup = a.sup
                begin = sup.begin_tick(a.commands)
                if a.commands:
                    a.commands = []
                self._events(now, a, begin.events)
                tick = a.core.step(now, own, peers, begin.order)
                a.last = tick
                v = sup.end_tick(now, now, own, tick, a.epoch_seen, a.command_seen)
                self._act(now, a, v.actions)
                if v.heartbeat:
                    a.ap.gcs_heartbeat(GCS_SYSID, now)
                self._events(now, a, v.events)
                self.record.tick(now, a.sysid, own, tick)
                if v.publish_state:
                    self._publish(now, a, own, tick, alive)
                idle = sup.idle(now, now)  # the daemon's housekeeping, after its tick
                if idle.events:
                    self._events(now, a, idle.events)
            if cfg.auto_go:
                self._maybe_go(now)
            if cfg.abort_in_phase is not None and self.aborted_at is None:
                self._maybe_abort(now, cfg.abort_in_phase)
            # An agent whose daemon is gone is no longer the team's: the autopilot flies it.
            live = [a for a in self.agents if a.flown(now)]
            # A joiner holding outside the team (onboard/agent/membership.py) waits for the operator.
            lasts = [a.last for a in live]
            if lasts and all(t is not None and (t.decision.flags & Flag.COMPLETE or t.decision.setting.holding)
                             for t in lasts) and any(t is not None and t.decision.flags & Flag.COMPLETE for t in lasts):
                done_at = done_at if done_at is not None else now
                if now - done_at >= cfg.tail_s:
                    break
            # A lone survivor that holds has ended the mission its own way: until an operator
            # acts it circles for ever, so a while of it is the whole story.
            if live and all(a.last and a.last.decision.setting.holding for a in live):
                held_at = held_at if held_at is not None else now
                if now - held_at >= cfg.hold_s:
                    break
            else:
                held_at = None
        self.record.finish(now, completed=done_at is not None, held=held_at is not None)
        return self.record

    def _own(self, a: _Agent, now: float) -> OwnState:
        """What the daemon's MAVLink adapter would make of the telemetry.

        Every vehicle's home is the mission origin, so the model's local frame is the mission's
        ENU frame: the estimate is read there, without a geodetic round trip per tick.
        """
        ap = a.ap
        valid = ap.position_valid() and not ap.gps_lost  # no fix: TelemetryFusion.position_valid
        if valid:
            n, e, alt = ap.estimate_local()
            pos = (e, n, alt - self.mission.origin.alt)
        else:
            pos = (0.0, 0.0, 0.0)
        vn, ve, vu = ap.model.ground_velocity
        st = ap.model.state
        return OwnState(
            t=now + a.clock_offset, pos=pos, vel=(ve, vn, vu), airspeed=st.airspeed, mode=int(ap.mode), armed=ap.armed,
            position_valid=valid, flying=not st.on_ground, heading=st.heading,  # ATTITUDE.yaw
            roll=st.bank,
        )

    def _publish(self, now: float, a: _Agent, own: OwnState, tick: Tick, alive: list[_Agent]) -> None:
        """Put ``a``'s state on the bus to every other agent in ``alive`` (those alive now)."""
        d = tick.decision
        msg = (now, PeerState(a.sysid, Kinematics(own.pos, tick.vel or own.vel), d.phase, d.epoch, d.flags, 0.0,
                              d.team_mask, d.heard_mask))
        cfg = self.cfg
        delay = cfg.latency_ms / 1000.0
        # Receivers that share a delivery time share one bus entry (N entries per tick, not
        # N²); the loss and jitter draws are the same, in the same order, as one per receiver.
        links = cfg.links if cfg.links and cfg.links.active(now) else None
        if cfg.loss <= 0 and cfg.jitter_ms <= 0 and links is None:
            # Every live agent, the sender too: its own state lands under its own sysid.
            self._seq += 1
            heapq.heappush(self._bus, (now + delay, self._seq, a.sysid, self._alive_ids, msg))
            return
        batch = []
        for b in alive:
            if b is a:
                continue
            if links is not None and links.blocked(a.sysid, b.sysid, now):
                self.record.count("cut")
                continue
            if cfg.loss > 0 and self.rng.random() < cfg.loss:
                self.record.count("lost")
                continue
            if cfg.jitter_ms > 0:
                self._seq += 1
                t_at = now + (delay + self.rng.uniform(0.0, cfg.jitter_ms / 1000.0))
                heapq.heappush(self._bus, (t_at, self._seq, a.sysid, frozenset((b.sysid,)), msg))
            else:
                batch.append(b.sysid)
        if batch:
            self._seq += 1
            heapq.heappush(self._bus, (now + delay, self._seq, a.sysid, frozenset(batch), msg))

    def _deliver(self, now: float) -> None:
        bus = self._bus
        while bus and bus[0][0] <= now + 1e-9:
            _, _, src, receivers, msg = heapq.heappop(bus)
            t_sent = msg[0]
            if len(receivers) < len(self._boxes):
                boxes = list({id(b): b for b in (self._by_sysid[r].box for r in receivers)}.values())
            else:
                boxes = list(self._boxes)
            for box in boxes:
                if box.fits[0] is receivers:
                    whole = box.fits[1]
                else:
                    whole = box.readers <= receivers
                    box.fits = (receivers, whole)
                if not whole:
                    if box.readers.isdisjoint(receivers):
                        continue
                    box = self._split(box, box.readers & receivers)
                    box.fits = (receivers, True)
                prev = box.msgs.get(src)
                if prev is None or prev[0] < t_sent:  # the peer layer drops what is older (replay)
                    box.msgs[src] = msg

    def _split(self, box: _Inbox, part: frozenset[int]) -> _Inbox:
        """Give the readers ``part`` of ``box`` an inbox of their own, as it is now."""
        new = _Inbox(part, dict(box.msgs))
        box.readers = box.readers - part
        box.fits = (None, False)
        for r in part:
            self._by_sysid[r].box = new
        self._boxes.append(new)
        return new

    def _maybe_go(self, now: float) -> None:
        """The operator's `go`, given when every live member is ready (as `vl-gcs go` checks)."""
        if self.go_epoch is not None:
            return
        live = [a for a in self.agents if a.flown(now) and a.last is not None]
        last = [a.last.decision for a in live if a.last is not None]
        if len(live) < sum(1 for a in self.agents if a.flown(now)):
            return
        if not live or not all(ready_for_go(d.phase, d.flags) for d in last):
            return
        epoch = fresh_epoch(*(d.epoch for d in last))
        self.go_epoch = epoch
        self.record.event(now, 0, f"operator go (epoch {epoch})")
        for a in live:
            if self.cfg.loss > 0 and self.rng.random() < self.cfg.loss:
                continue  # this agent missed it: it must follow its peers
            self._command(a, CommandCode.GO, epoch, now)


    def _maybe_abort(self, now: float, phase: int) -> None:
        """`vl-gcs abort` 10 s into ``phase``: every agent back to Phase 1, then a fresh `go`."""
        live = [a for a in self.agents if a.flown(now) and a.last is not None]
        last = [a.last.decision for a in live if a.last is not None]
        if self._abort_due is None:
            if live and all(d.phase >= phase for d in last):
                self._abort_due = now + 10.0
            return
        if now < self._abort_due:
            return
        epoch = fresh_epoch(*(d.epoch for d in last))
        self.aborted_at = now
        self.go_epoch = None  # the operator may give `go` again once the team is ready
        self.record.event(now, 0, f"operator abort (epoch {epoch})")
        for a in live:
            self._command(a, CommandCode.ABORT, epoch, now)

    # ------------------------------------------------------------------ the daemon's side
    def _command(self, a: _Agent, code: CommandCode, epoch: int, now: float) -> None:
        """An operator command reaches ``a``'s peer link (taken at its next tick)."""
        self._cmd_seq += 1
        a.commands.append(OperatorCommand(GCS_SYSID, code, epoch, self._cmd_seq, round(now * 1000)))
        a.epoch_seen, a.command_seen = epoch, code

    def _act(self, now: float, a: _Agent, actions: tuple[Action, ...]) -> None:
        for act in actions:
            if isinstance(act, AttitudeTarget):
                a.ap.force_roll(act.roll)
                continue
            res = a.ap.handle_command(act.command, act.params, is_int=act.is_int, frame=act.frame, now=now)
            if res != 0:
                self.record.count(f"nack_{act.command}_{res}")

    def _events(self, now: float, a: _Agent, events: tuple[Event, ...]) -> None:
        for e in events:
            if e.kind is not DaemonEvent.AGENT:  # the phase manager's: FlightRecord.tick has them
                self.record.event(now, a.sysid, e.text)

    def _silent(self, a: _Agent, now: float) -> None:
        """An agent that does not tick: deaf (its supervisor's housekeeping runs, but nothing
        it sends reaches the cut link), handing over after a crash, or gone."""
        if a.daemon is Daemon.STOPPING:
            self._stop_step(now, a, a.sup.stopping(now, int(a.ap.mode)))
        elif a.daemon is Daemon.UP:
            self._events(now, a, a.sup.idle(now, a.last_rx).events)

    def _stop_step(self, now: float, a: _Agent, s: Stopping) -> None:
        self._events(now, a, s.events)
        if not a.deaf:
            self._act(now, a, s.actions)
        if s.done:
            a.daemon = Daemon.GONE
            if s.confirmed is False and s.mode is not None:
                self.record.event(now, a.sysid, f"the autopilot did not confirm {s.mode.name}")

    def _fault_phase_reached(self, f: DaemonFault, now: float) -> bool:
        assert f.phase is not None
        if f.sysid:
            t = self._by_sysid[f.sysid].last
            return t is not None and t.decision.phase >= f.phase
        team = [a.last for a in self.agents if a.flown(now)]
        return bool(team) and all(t is not None and t.decision.phase >= f.phase for t in team)

    def _apply_faults(self, now: float) -> None:
        """The daemon-side faults at ``now`` (before the agents tick)."""
        K = DaemonFaultKind
        clocks: dict[int, float] = {}  # sysid -> the sum of its active clock steps
        for i, f in enumerate(self.cfg.faults):
            start = self._fault_start[i]
            if start is None:
                if not self._fault_phase_reached(f, now):
                    continue
                start = self._fault_start[i] = now + f.at
            # The ticks are i·TICK: a start or an end on the grid is taken on it, not a tick late.
            active = start - _EPS <= now < start + f.duration - _EPS
            a = self._by_sysid.get(f.sysid)
            if f.kind == K.TELEMETRY_LOSS:
                assert a is not None
                if active != a.deaf:
                    a.deaf = active
                    self.record.event(now, a.sysid, "autopilot link cut (injected)" if active
                                      else "autopilot link back (injected)")
            elif f.kind == K.GPS_LOSS:
                assert a is not None
                a.ap.gps_lost = active
            elif f.kind == K.CLOCK_JUMP:
                clocks[f.sysid] = clocks.get(f.sysid, 0.0) + (f.step if active else 0.0)
            elif now >= start - _EPS and i not in self._fired:
                self._fired.add(i)
                if f.kind == K.ABORT_RTL:
                    flying = [b for b in self.agents if b.flown(now) and (not f.sysid or b.sysid == f.sysid)]
                    epoch = fresh_epoch(*(b.last.decision.epoch for b in flying if b.last is not None))
                    self.record.event(now, 0, f"operator abort --rtl (epoch {epoch})")
                    for b in flying:
                        self._command(b, CommandCode.ABORT_RTL, epoch, now)
                elif a is not None and a.daemon is Daemon.UP:
                    if f.kind == K.KILL:
                        a.daemon = Daemon.GONE
                        self.record.event(now, a.sysid, "daemon killed (injected)")
                    else:
                        self.record.event(now, a.sysid, "daemon crashed (injected)")
                        a.daemon = Daemon.STOPPING
                        self._stop_step(now, a, a.sup.begin_stop(now, int(a.ap.mode)))
        for sysid, step in clocks.items():
            self._clock(self._by_sysid[sysid], step, now)

    def _clock(self, a: _Agent, offset: float, now: float) -> None:
        """The autopilot's clock ``offset`` s off the simulated time: seen as a jump at once,
        believed (re-based) once it has held CLOCK_CONFIRM_S, as the daemon's telemetry does."""
        if offset == a.clock_offset:
            a.clock_pending = None
            return
        if a.clock_pending is None or a.clock_pending[0] != offset:
            a.clock_pending = (offset, now)
            if a.daemon is Daemon.UP and not a.deaf:
                self._events(now, a, a.sup.clock(offset - a.clock_offset, None))
        elif now - a.clock_pending[1] >= CLOCK_CONFIRM_S - _EPS:
            step, a.clock_offset, a.clock_pending = offset - a.clock_offset, offset, None
            if a.daemon is Daemon.UP and not a.deaf:
                self._events(now, a, a.sup.clock(None, step))


def simulate(mission: Mission, cfg: SimConfig) -> FlightRecord:
    """Fly ``mission`` in lockstep and return its record (report, truth, ticks)."""
    return Simulation(mission, cfg).run()
