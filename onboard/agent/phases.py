"""The phase manager (Section III-A, Table I) as a pure state machine.

Inputs each tick: the time, the agent's own position/velocity, its peers' last states with their
ages, and an operator command if one arrived. Outputs: the phase, the command epoch, the flags
the agent publishes, and the controller setting of Table I for the live team.

What we add to the paper, which assumed ideal all-to-all links:
- phase changes are monotone within a command epoch and agreed: an agent adopts a later phase
  seen in a peer's (authenticated) state of the same epoch, and adopts a newer epoch seen in a
  peer's state as if it had received the command itself, so none is left behind;
- an agent advances on its own criteria only when no live member is behind it, so no agent
  runs more than one phase ahead of any live peer;
- N and M follow the agreed team (onboard/agent/membership.py): in Phases 0-1 the peers heard on the
  circle; from the `go` on, a silent member keeps its slot as a ghost while a peer still hears
  it or for ``Rules.hold_s``, a joiner is not taken in and holds, and a side without a majority
  of its team does not advance the phase: a member lost leaves the others re-forming with N-1
  after the hold-off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum, StrEnum
from itertools import chain

import numpy as np

from onboard.agent.membership import Membership, Rules, TeamView
from onboard.law import coordination as co
from onboard.law import guidance
from onboard.mission import Mission
from protocol.epochs import command_of_phase, supersedes
from protocol.flags import WP_SHIFT, Flag
from protocol.messages import CommandCode


class Phase(IntEnum):
    TAKEOFF = 0
    WAIT = 1
    TRANSITION = 2
    FORMATION = 3
    MISSION = 4


_MISSION = int(Phase.MISSION)  # an IntEnum against an array costs a conversion per tick

# The published flag bits live in the protocol, so that the GCS reads them without onboard.
# As ints for the per-tick arithmetic: an IntFlag operation costs a microsecond.
_ON_CIRCLE, _PATTERN, _READY, _SYNCED, _FORMED, _COMPLETE, _ALONE = (
    int(f) for f in (Flag.ON_CIRCLE, Flag.PATTERN, Flag.READY, Flag.SYNCED, Flag.FORMED, Flag.COMPLETE, Flag.ALONE)
)


class VirtualLeaderKind(StrEnum):
    """Which VL a phase's law is about (Table I)."""

    BEACON = "beacon"  # X_c, the waiting circle's centre (or a lone agent's own centre)
    CENTROID = "centroid"  # the team's centre of mass, Eq. (8)


class VlMotion(StrEnum):
    """How the VL moves (Table I): u_d of Eq. (9)."""

    NONE = "none"
    CIRCLING = "circling"  # about X_c (Phase 3)
    WAYPOINTS = "waypoints"  # along the route (Phase 4)


class EventKind(StrEnum):
    """What an agent event tells: the daemon publishes each kind with its EventCode."""

    PHASE = "phase"  # a phase change ("phase 1 -> 2: ...")
    ALONE = "alone"  # left alone in Phases 2-4: it holds, or flies on as its own VL
    EPOCH = "epoch"  # a command epoch noted during the take-off
    WAYPOINT = "waypoint"  # the VL reached a route waypoint
    TEAM = "team"  # the agreed team changed (onboard/agent/membership.py)


class AgentEvent(str):
    """An event of a tick: its text (what is logged and shown, and compares as a str) and its kind."""

    kind: EventKind

    def __new__(cls, kind: EventKind, text: str) -> AgentEvent:
        event = super().__new__(cls, text)
        event.kind = kind
        return event


@dataclass(frozen=True, slots=True)
class Order:
    """An operator's command as the phase manager takes it: GO or ABORT with its epoch.

    Not the wire's :class:`protocol.messages.OperatorCommand` (sender, seq, stamp, target): the
    supervisor (onboard/agent/supervisor.py) turns each of those into an Order, ABORT_RTL into
    ABORT and an RTL of its own, since the phase manager's part of both aborts is the same.
    """

    code: CommandCode
    epoch: int


@dataclass(frozen=True, slots=True)
class Kinematics:
    """A position (ENU m about the mission origin) and velocity (ENU m/s)."""

    pos: tuple[float, float, float]
    vel: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class PeerState:
    """A peer's last state as the peer link delivers it."""

    sysid: int
    kin: Kinematics
    phase: int
    epoch: int
    flags: int
    age: float  # s since the peer produced it
    team: int | None = None  # the sender's agreed team, a mask over team.sysids (onboard/agent/membership.py)
    heard: int | None = None  # the peers the sender hears, same mask


def extrapolated(p: PeerState) -> tuple[float, float, float]:
    """A peer's position now: its state is ``age`` old, so carry it along its velocity."""
    (px, py, pz), (vx, vy, vz) = p.kin.pos, p.kin.vel
    return (px + vx * p.age, py + vy * p.age, pz + vz * p.age)


_NO_PEERS = np.zeros((0, 3))
_NO_PEERS.setflags(write=False)


@dataclass(frozen=True, slots=True)
class PeerColumns:
    """A list of peer states as arrays, one row per state in the list's order."""

    sysid: np.ndarray  # (K,) int
    phase: np.ndarray  # (K,) int
    epoch: np.ndarray  # (K,) int
    flags: np.ndarray  # (K,) int
    age: np.ndarray  # (K,) s
    pos: np.ndarray  # (K, 3) extrapolated() positions
    vel: np.ndarray  # (K, 3)
    team: np.ndarray | None = None  # (K,) masks, -1 where not published
    heard: np.ndarray | None = None  # (K,) masks, 0 where not published

    @staticmethod
    def of(peers: list[PeerState]) -> PeerColumns:
        n = len(peers)
        ints = np.fromiter(chain.from_iterable([(p.sysid, p.phase, p.epoch, p.flags) for p in peers]),
                           np.int64, 4 * n).reshape(n, 4).T
        P = np.fromiter(chain.from_iterable([p.kin.pos for p in peers]), float, 3 * n).reshape(n, 3)
        W = np.fromiter(chain.from_iterable([p.kin.vel for p in peers]), float, 3 * n).reshape(n, 3)
        age = np.fromiter([p.age for p in peers], float, n)
        team = np.fromiter([-1 if p.team is None else p.team for p in peers], np.int64, n)
        heard = np.fromiter([p.heard or 0 for p in peers], np.int64, n)
        return PeerColumns(ints[0], ints[1], ints[2], ints[3], age, P + W * age[:, None], W, team, heard)


class PeerTable(list):
    """A list of PeerState that keeps its columns once built: treat it as immutable then.

    The phase manager reads its peers as columns, so that a tick costs a few array operations
    however many peers there are. A plain list is put into columns on every call; the lockstep
    simulator hands one table to every agent whose inbox holds the same states, so that they
    are put into columns once. A state of the reader's own sysid is ignored, as in live_peers.
    """

    __slots__ = ("_columns",)
    _columns: PeerColumns

    def columns(self) -> PeerColumns:
        try:
            return self._columns
        except AttributeError:
            self._columns = PeerColumns.of(self)
            return self._columns


def peer_columns(peers: list[PeerState]) -> PeerColumns:
    """The columns of ``peers``, those a PeerTable keeps if it is one."""
    return peers.columns() if isinstance(peers, PeerTable) else PeerColumns.of(peers)


def live_peers(peers: list[PeerState], sysid: int, timeout: float) -> list[PeerState]:
    """The peers other than ``sysid`` heard within ``timeout``."""
    return [p for p in peers if p.age <= timeout and p.sysid != sysid]


@dataclass(frozen=True, slots=True)
class Setting:
    """Table I for the live team: which law, which pattern, which circle, which VL."""

    phase: int
    members: tuple[int, ...]  # sysids of the live team, sorted; the agent's own among them
    M: int
    r0: float
    omega0: float
    vl: VirtualLeaderKind
    vl_motion: VlMotion
    constraint: tuple[int, float] | None  # (sysid j, theta_d) of Corollary 2.4
    # Alone in Phases 2-4 under safety.lone = "hold": no criterion of its own moves it on.
    holding: bool = False
    center: tuple[float, float] | None = None  # the beacon, if not X_c (a lone agent's circle)

    @property
    def N(self) -> int:
        return len(self.members)


@dataclass(frozen=True, slots=True)
class DecisionCache:
    """What the phase manager computed on its way that the controller would otherwise compute
    again (O(N·M)). A performance cache, not part of the decision: without it (None) the core
    computes the same values itself (tests/onboard/agent/test_agent_phases.py)."""

    # The polar state (2) of the team about the VL, (r, theta, r_dot, theta_dot) in
    # setting.members order, and the order parameters p_1..p_M of its phases (those of ``potential``).
    polar: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    order: np.ndarray
    peer_pos: np.ndarray | None = None  # (K, 3) every live peer's position, extrapolated
    peer_vel: np.ndarray | None = None  # (K, 3) their velocities, in the same order


@dataclass(frozen=True, slots=True)
class Decision:
    phase: int
    epoch: int
    flags: int
    wp_index: int
    setting: Setting
    vl: guidance.VirtualLeader
    team_pos: np.ndarray  # (N, 2) positions of the members in setting.members order
    team_vel: np.ndarray
    potential: float
    potential_min: float
    events: tuple[AgentEvent, ...] = ()
    cache: DecisionCache | None = field(default=None, repr=False, compare=False)
    team_mask: int | None = None  # the agreed team (onboard/agent/membership.py), published in the state
    heard_mask: int | None = None  # the peers heard, published in the state


@dataclass(frozen=True, slots=True)
class _Members:
    """The live peers on the circle or beyond (Phase >= 1): what the team is made of."""

    sysid: np.ndarray
    phase: np.ndarray
    epoch: np.ndarray
    pos: np.ndarray  # (K, 3) where they are now
    vel: np.ndarray  # (K, 3)


_NO_MEMBERS = _Members(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), _NO_PEERS, _NO_PEERS)


@dataclass(frozen=True, slots=True)
class _View:
    setting: Setting
    X: np.ndarray
    V: np.ndarray
    vl: guidance.VirtualLeader
    polar: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    p: np.ndarray
    U: float
    U_star: float
    k: int  # this agent's index in setting.members

    @property
    def r(self) -> np.ndarray:
        return self.polar[0]

    @property
    def theta(self) -> np.ndarray:
        return self.polar[1]


@dataclass
class _Timers:
    ready_since: float | None = None
    synced_since: float | None = None
    formed_since: float | None = None
    filt: dict[str, float] = field(default_factory=dict)  # low-passed criterion signals
    t_filt: float | None = None

    def smooth(self, now: float, tau: float, **signals: float) -> dict[str, float]:
        """First-order low-pass of the criterion signals: GPS noise must not break a dwell."""
        a = 1.0 if self.t_filt is None else 1.0 - math.exp(-max(now - self.t_filt, 0.0) / tau)
        self.t_filt = now
        for k, v in signals.items():
            self.filt[k] = v if k not in self.filt else self.filt[k] + a * (v - self.filt[k])
        return self.filt


@dataclass
class PhaseManager:
    """One agent's phase manager. Call ``step`` every control tick."""

    mission: Mission
    sysid: int
    phase: int = Phase.TAKEOFF
    epoch: int = 0
    wp_index: int = 0
    _timers: _Timers = field(default_factory=_Timers)
    _x_d: tuple[float, float] = (0.0, 0.0)
    # The nominal ground speed of Table I, set by the core for the wind (onboard/law/wind.py);
    # None: the mission's V0 = |omega0|·R0.
    ground_speed: float | None = None
    _last_setting: tuple[tuple[int, float | None, int, bool], Setting] | None = field(default=None, repr=False)
    _alone: bool = field(default=False, repr=False)
    rules: Rules = field(default_factory=Rules)
    _membership: Membership | None = field(default=None, repr=False)
    _team: TeamView | None = field(default=None, repr=False)

    def _V0(self) -> float:
        return self.mission.V0 if self.ground_speed is None else self.ground_speed

    def _omega0(self) -> float:
        w = self.mission.waiting
        return w.omega0 if self.ground_speed is None else w.direction * self.ground_speed / w.R0

    _beacon: guidance.VirtualLeader = field(init=False, repr=False)

    def __post_init__(self) -> None:
        w = self.mission.waiting
        # Phases 1-2 share one beacon VL, read-only since every Decision of theirs carries it.
        self._beacon = guidance.beacon(w.center.as_tuple())
        for a in (self._beacon.pos, self._beacon.vel, self._beacon.acc):
            a.setflags(write=False)
        xd = guidance.departure_point(w.center.as_tuple(), w.R0, w.direction,
                                      self.mission.route.waypoints[0].as_tuple())
        self._x_d = (float(xd[0]), float(xd[1]))

    def step(
        self,
        now: float,
        own: Kinematics,
        peers: list[PeerState],
        command: Order | None = None,
        takeoff_done: bool = False,
    ) -> Decision:
        m = self.mission
        events: list[AgentEvent] = []
        c = peer_columns(peers)
        live = ((c.age <= m.peers.timeout) & (c.sysid != self.sysid)).nonzero()[0]  # live_peers()
        epoch, phase = c.epoch[live], c.phase[live]

        # 1. Operator command with a fresh epoch.
        if command is not None and supersedes(command.epoch, self.epoch):
            self._new_epoch(command.epoch, command.code, events, "operator")
        # 2. A newer epoch seen in a peer's state: follow it as if commanded (the first such).
        if live.size:
            j = int(epoch.argmax())
            if supersedes(int(epoch[j]), self.epoch):
                code = command_of_phase(int(phase[j]))
                self._new_epoch(int(epoch[j]), code, events, f"peer {int(c.sysid[live[j]])}")
        # 3. Phase 0 ends by the autopilot's own procedure (the daemon says when).
        if self.phase == Phase.TAKEOFF and takeoff_done:
            self._enter(Phase.WAIT, events, "at WP0")
        # 4. A later phase of a peer in the same epoch is adopted (monotone, agreed).
        if self.phase >= Phase.WAIT:
            same = epoch == self.epoch
            ahead = int(phase[same].max()) if same.any() else self.phase
            if ahead > self.phase:
                self._enter(ahead, events, "adopted from a peer")
            if self.phase == Phase.MISSION:
                wps = c.flags[live[same & (phase == _MISSION)]] >> WP_SHIFT
                self.wp_index = max(self.wp_index, int(wps.max())) if wps.size else self.wp_index

        wait = int(Phase.WAIT)
        peer_pos = peer_vel = None
        self._team = None
        if self.phase >= wait:
            peer_pos, peer_vel = c.pos[live], c.vel[live]
            sel = phase >= wait
            if self.rules.enabled:
                self._team = tv = self._agreed(now, own, c, live, phase, epoch)
                events.extend(AgentEvent(EventKind.TEAM, e) for e in tv.events)
                sel = tv.real
            if sel.all():
                members = _Members(c.sysid[live], phase, epoch, peer_pos, peer_vel)
            else:
                members = _Members(c.sysid[live[sel]], phase[sel], epoch[sel], peer_pos[sel], peer_vel[sel])
        else:
            members = _NO_MEMBERS
        entered = self.phase
        v = self._view(own, members)
        # No criterion applies in Phase 0, and entering Phase 1 restarts the filters.
        flags = self._criteria(now, v, members, events) if self.phase >= wait else 0
        if self.phase != entered:  # a transition in this tick: Table I of the new phase
            v = self._view(own, members)
            flags = (flags & (_READY | _SYNCED | _FORMED)) | self._criteria(
                now, v, members, events
            )
        if self._team is not None:
            self._observe(now, v)
        if self.phase >= Phase.WAIT and not members.sysid.size:
            flags |= _ALONE
        alone = self.phase >= Phase.TRANSITION and v.setting.N == 1
        if alone != self._alone:
            self._alone = alone
            if alone:
                events.append(AgentEvent(EventKind.ALONE, f"alone in phase {self.phase}: " + (
                    "holds (safety.lone = hold)" if v.setting.holding
                    else "flies on as its own virtual leader (safety.lone = route)")))
        flags |= min(self.wp_index, 255) << WP_SHIFT
        return Decision(
            phase=self.phase, epoch=self.epoch, flags=int(flags), wp_index=self.wp_index,
            setting=v.setting, vl=v.vl, team_pos=v.X, team_vel=v.V, potential=v.U,
            potential_min=v.U_star, events=tuple(events),
            cache=DecisionCache(v.polar, v.p, peer_pos, peer_vel),
            team_mask=None if self._team is None else self._team.team_mask,
            heard_mask=None if self._team is None else self._team.heard_mask,
        )

    def _view(self, own: Kinematics, members: _Members) -> _View:
        """The team in sysid order: this agent and ``members``, where they are now, how fast."""
        ghosts = self._team.ghosts if self._team is not None else ()
        n_heard = members.sysid.size + 1
        n = n_heard + len(ghosts)
        # The sysids as a list: sorting a few ints is cheaper than the arrays' calls.
        ids = [self.sysid, *members.sysid.tolist(), *ghosts]
        order = sorted(range(n), key=ids.__getitem__)  # stable, as np.argsort(kind="stable")
        ranked = [ids[i] for i in order]
        setting = self._setting_of(ranked)
        if not ghosts and len(set(ranked)) == n:
            # The common case: the rows put in sysid order as lists, one array each.
            xs = [own.pos[:2], *members.pos[:, :2].tolist()]
            vs = [own.vel[:2], *members.vel[:, :2].tolist()]
            X = np.array([xs[i] for i in order], dtype=float)
            V = np.array([vs[i] for i in order], dtype=float)
            return self._view_of(setting, X, V)
        X = np.empty((n, 2))
        V = np.empty((n, 2))
        X[0] = own.pos[:2]
        V[0] = own.vel[:2]
        X[1:n_heard] = members.pos[:, :2]
        V[1:n_heard] = members.vel[:, :2]
        if ghosts:
            assert self._membership is not None
            beacon = setting.center or self.mission.waiting.center.as_tuple()
            X[n_heard:], V[n_heard:] = self._membership.ghost_rows(
                self._now, ghosts, setting.vl == "centroid", X[:n_heard], V[:n_heard], beacon, setting.omega0)
        if n > 1:
            if len(set(ranked)) < n:  # a sysid twice: each of its rows holds its last state
                last = {s: i for i, s in enumerate(ids)}
                order = [last[s] for s in setting.members]
            perm = np.array(order)
            X, V = X[perm], V[perm]
        return self._view_of(setting, X, V)

    def _view_of(self, setting: Setting, X: np.ndarray, V: np.ndarray) -> _View:
        """The view of the team ``X``, ``V`` (rows in setting.members order)."""
        vl = self._virtual_leader(setting, X, V)
        pol = co.polar(X - vl.pos, V - vl.vel)
        pat = co.pattern(setting.N, setting.M, self.mission.gains.K_pattern)
        p = co.order_parameters(pol[1], setting.M)
        U = co.potential_of_order(p, pat.weights)
        return _View(setting, X, V, vl, pol, p, U, pat.U_star, setting.members.index(self.sysid))

    def _setting_of(self, members: list[int]) -> Setting:
        """setting(members), the last one again while neither the team nor Table I changed."""
        key = (self.phase, self.ground_speed, self.wp_index, self._team is not None and self._team.outsider)
        last = self._last_setting
        if last is not None and last[0] == key and last[1].members == tuple(members):
            return last[1]
        s = self.setting(members)
        self._last_setting = (key, s)
        return s

    def _criteria(self, now: float, v: _View, members: _Members, events: list[AgentEvent]) -> int:
        """Flags of this tick, and the transitions whose criteria hold."""
        m = self.mission
        t = m.transitions
        r, theta, k, setting = v.r, v.theta, v.k, v.setting
        tm = self._timers
        # Only the signals this phase judges: each is filtered on its own, and a phase change
        # restarts the filters, so those left out are not missed.
        signals = {"own_r": abs(float(r[k]) - setting.r0), "dU": v.U - v.U_star}
        if self.phase >= Phase.TRANSITION:
            signals["max_r"] = float(np.abs(r - setting.r0).max())
        if self.phase == Phase.TRANSITION:
            signals["spread"] = co.phase_spread(theta)
        f = tm.smooth(now, t.filter_s, **signals)
        flags = 0
        if self.phase >= Phase.WAIT:
            if f["own_r"] <= t.radius_tol:
                flags |= _ON_CIRCLE
            if f["dU"] <= t.potential_eps:
                flags |= _PATTERN

        def behind() -> bool:
            # Without a majority of its team heard, or with a member nobody on its side hears
            # (held as a ghost until the hold-off), a side waits (onboard/agent/membership.py).
            if self._team is not None and (not self._team.quorate or self._team.unheard):
                return True
            return bool(np.any((members.phase < self.phase) & (members.epoch == self.epoch)))

        if self.phase == Phase.WAIT:
            ok = bool(flags & _ON_CIRCLE and flags & _PATTERN)
            tm.ready_since = _held(tm.ready_since, ok, now)
            if ok and _dwelt(tm.ready_since, now) >= t.dwell_s:
                flags |= _READY
        if setting.holding:
            return flags
        if self.phase == Phase.TRANSITION and not t.synchronise:
            # One layer (mission.py): no synchronisation, the splay goes straight to formation.
            flags |= _SYNCED
            if not behind():
                self._enter(Phase.FORMATION, events, "synchronisation skipped (transitions.synchronise = false)")
        elif self.phase == Phase.TRANSITION:
            ok = f["max_r"] <= t.radius_tol and f["spread"] <= math.radians(t.sync_spread_deg)
            tm.synced_since = _held(tm.synced_since, ok, now)
            if ok and _dwelt(tm.synced_since, now) >= t.dwell_s:
                flags |= _SYNCED
                if not behind():
                    self._enter(Phase.FORMATION, events, "synchronized")
        elif self.phase == Phase.FORMATION:
            # Alone, the agent is the team's VL, on the waiting circle by the Phase 1 law.
            lone = setting.N == 1
            ok = bool(f["max_r"] <= (t.radius_tol if lone else t.formation_tol) and flags & _PATTERN)
            tm.formed_since = _held(tm.formed_since, ok, now)
            if ok and _dwelt(tm.formed_since, now) >= t.dwell_s:
                flags |= _FORMED
                arc = guidance.arc_to(m.waiting.center.as_tuple(), v.X[k] if lone else v.vl.pos,
                                      self._x_d, m.waiting.direction)
                if min(arc, 2 * math.pi - arc) <= math.radians(t.xd_tol_deg) and not behind():
                    self._enter(Phase.MISSION, events, "formation at X_d")
        elif self.phase == Phase.MISSION:
            wps = [w.as_tuple() for w in m.route.waypoints]
            prog = guidance.route_progress(v.vl.pos, wps, self.wp_index, m.route.acceptance_radius)
            if prog.index != self.wp_index:
                events.append(AgentEvent(EventKind.WAYPOINT, f"waypoint {prog.index} reached"))
            self.wp_index = prog.index
            if prog.done:
                flags |= _COMPLETE
            if f["max_r"] <= t.formation_tol:
                flags |= _FORMED
        return flags

    def setting(self, members: list[int]) -> Setting:
        """Table I for this agent's phase and the given live members."""
        m = self.mission
        N = len(members)
        constraint = None
        # Corollary 2.4 pins a member's phase about the VL: a team of one has no phase (it is
        # its own VL, r = 0), and its pull there once flew a lone survivor north at full speed.
        if self.phase >= Phase.FORMATION and m.formation.theta_d is not None and N > 1:
            constraint = (members[0], m.formation.theta_d)
        splay = not m.transitions.synchronise and self.phase == Phase.TRANSITION
        if self._team is not None and self._team.outsider and self.phase >= Phase.TRANSITION:
            # A joiner no team takes in holds on the waiting circle in its own layer.
            return Setting(self.phase, tuple(members), 1, m.waiting.R0, self._omega0(),
                           VirtualLeaderKind.BEACON, VlMotion.NONE, None, True)
        if N == 1 and self.phase >= Phase.TRANSITION:
            # A team of one is the centroid of itself (r = r0 = 0): the law reduces to the VL's
            # guidance u_d, which it flies on the route's legs. The VL's circling guidance is
            # too soft for an aircraft (capped at the steady circle's own need, it loops 90 m
            # wide): a lone agent circles with the Phase 1 law about the circle's centre.
            hold = m.safety.lone == "hold"
            wps = m.route.waypoints
            if self.phase == Phase.MISSION and not hold and self.wp_index < len(wps):
                return Setting(self.phase, tuple(members), 1, 0.0, 0.0, VirtualLeaderKind.CENTROID,
                               VlMotion.WAYPOINTS, None)
            centre = None  # X_c: the waiting circle in Phases 2-3
            if self.phase == Phase.MISSION:  # the waypoint flown to under "hold", else the last
                centre = wps[min(self.wp_index, len(wps) - 1)].as_tuple()
            return Setting(self.phase, tuple(members), 1, m.waiting.R0, self._omega0(),
                           VirtualLeaderKind.BEACON, VlMotion.NONE, None, hold, centre)
        if self.phase <= Phase.WAIT or splay:
            M = m.waiting.M if (m.waiting.M and N % m.waiting.M == 0) else N
            return Setting(self.phase, tuple(members), M, m.waiting.R0, self._omega0(),
                           VirtualLeaderKind.BEACON, VlMotion.NONE, None)
        if self.phase == Phase.TRANSITION:
            return Setting(self.phase, tuple(members), 1, m.waiting.R0, self._omega0(),
                           VirtualLeaderKind.BEACON, VlMotion.NONE, None)
        # A team of one (safety.lone = "route") is the centroid of itself: r = r0 = 0, and the
        # law reduces to the VL's guidance u_d, which it then flies.
        motion = VlMotion.CIRCLING if self.phase == Phase.FORMATION else VlMotion.WAYPOINTS
        return Setting(self.phase, tuple(members), N, m.formation_radius(N), 0.0, VirtualLeaderKind.CENTROID,
                       motion, constraint)

    def _virtual_leader(self, s: Setting, X: np.ndarray, V: np.ndarray) -> guidance.VirtualLeader:
        m = self.mission
        if s.vl == VirtualLeaderKind.BEACON:
            return self._beacon if s.center is None else guidance.beacon(s.center)
        pos, vel = co.centre_of_mass(X, V)
        g = m.gains
        if s.vl_motion == VlMotion.CIRCLING:
            u_d = guidance.circling_acceleration(
                pos, vel, m.waiting.center.as_tuple(), m.waiting.R0, self._omega0(),
                g.K_vl_r, g.K_vl_v,
            )
        else:
            wps = m.route.waypoints
            if self.wp_index < len(wps):
                u_d = guidance.waypoint_acceleration(
                    pos, vel, wps[self.wp_index].as_tuple(), self._V0(), g.K_vl_v, g.vl_max_accel
                )
            else:  # route flown: the team circles the last waypoint in formation
                # A vector field at V0 with the circle's turn fed forward: the law (3) guidance
                # asks for braking below the airspeed floor from within the acceptance radius,
                # and capped at the steady need V0·|omega0| it wandered 125 m off the circle;
                # with the turn fed forward that cap leaves room to correct.
                u_d = guidance.orbit_acceleration(
                    pos, vel, wps[-1].as_tuple(), m.waiting.R0, m.waiting.direction, self._V0(),
                    g.K_vl_v, min(g.vl_max_accel, self._V0() * abs(self._omega0())),
                )
        return guidance.VirtualLeader(pos, vel, u_d)

    _now: float = field(default=0.0, repr=False)

    def _agreed(self, now: float, own: Kinematics, c: PeerColumns, live: np.ndarray, phase: np.ndarray,
                epoch: np.ndarray) -> TeamView:
        if self._membership is None:
            self._membership = Membership(self.sysid, self.mission.team.sysids, self.rules)
        self._now = now
        team = c.team[live] if c.team is not None else np.full(live.size, -1, np.int64)
        heard = c.heard[live] if c.heard is not None else np.zeros(live.size, np.int64)
        tv = self._membership.update(now, self.phase, self.epoch, c.sysid[live], phase, epoch, team, heard,
                                     np.asarray(own.pos), c.pos[live])
        if not tv.quorate and self.mission.safety.lone == "hold":
            # "hold" is the cautious setting: a side without its majority flies only what it
            # hears (alone, it holds where it is) rather than on with its ghosts.
            tv = replace(tv, ghosts=())
        return tv

    def _observe(self, now: float, v: _View) -> None:
        assert self._membership is not None and self._team is not None
        heard = self._team.team - set(self._team.ghosts)
        beacon = v.setting.vl == VirtualLeaderKind.BEACON
        self._membership.observe(now, v.setting.members, v.X, v.V, v.vl.pos, v.vl.vel, beacon, heard)

    def _new_epoch(self, epoch: int, code: CommandCode, events: list[AgentEvent], by: str) -> None:
        self.epoch = epoch
        if self.phase == Phase.TAKEOFF:
            text = f"epoch {epoch} ({code.name.lower()} from {by}) noted in take-off"
            events.append(AgentEvent(EventKind.EPOCH, text))
            return
        target = Phase.TRANSITION if code == CommandCode.GO else Phase.WAIT
        self.phase = Phase.WAIT  # an epoch restarts the phase sequence; go then lifts it to 2
        self.wp_index = 0
        self._timers = _Timers()
        self._enter(target, events, f"{code.name.lower()} (epoch {epoch}) from {by}")

    def _enter(self, phase: int, events: list[AgentEvent], why: str) -> None:
        if phase == self.phase:
            return
        events.append(AgentEvent(EventKind.PHASE, f"phase {self.phase} -> {phase}: {why}"))
        self.phase = int(phase)
        self._timers = _Timers()


def _held(since: float | None, ok: bool, now: float) -> float | None:
    if not ok:
        return None
    return now if since is None else since


def _dwelt(since: float | None, now: float) -> float:
    """How long a criterion has held (since ``_held`` started it); -inf if it does not hold."""
    return -math.inf if since is None else now - since
