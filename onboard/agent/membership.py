"""The agreed team: who the formation is made of when links fail (pure, no IO).

The paper's flights failed through incoherent decisions when links failed: each agent's N, r0,
pattern and virtual leader followed whoever it happened to hear. Here the team an agent flies
with (its N, M, slots and the members its VL is the centroid of) is its *agreed team* T:

- In Phases 0-1 admission is open: T is the agent and every peer heard on the circle (the splay
  re-forms with whoever arrives), as before.
- From the operator's `go` (a new epoch) T may only shrink by hold-off or grow back: the
  *known* members K of the epoch are those in T at the go (or, for an agent that takes the
  epoch from a peer, the peers whose published team includes it). A peer heard in Phases 2-4
  that is not known is a *joiner*: it is not admitted, and the joiner itself, seeing that no
  team includes it, holds on the waiting circle in its own layer (an `abort` re-opens the
  team in Phase 1).
- A known member that falls silent keeps its slot as a *ghost* while any peer the agent hears
  still hears it (its state carries the peers it hears, ``heard``), and for ``hold_s`` after
  anyone last heard it. A ghost flies, as far as the others know, where it was relative to the
  VL (its last offset, turned at omega0 about the beacon in Phases 1-2): the centroid of the
  team (Eq. 8) is estimated from the members heard and the ghosts' offsets, so the N, r0 and VL
  of a team cut in two stay those of the whole team on both sides.
- A side advances the phase on its own criteria only when it holds a strict majority of its T
  (``quorate``): the minority of a partition waits, and after healing adopts the majority's
  phase by the ordinary agreement rule.
- Members are removed only by the hold-off, which every agent on a side measures from the same
  silence, and a known member heard again is taken back at once: the team views of agents that
  hear each other agree except for a tick or two at the edges of a fault.

Masks (``team``, ``heard`` in the state) are bit i for ``team.sysids[i]``; for teams of more
than :data:`MAX_TEAM` the rule is off and T follows the live peers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

MAX_TEAM = 32  # bits of the state's team and heard masks (protocol/messages.py)


@dataclass(frozen=True, slots=True)
class Rules:
    enabled: bool = True
    # s a silent member keeps its slot: longer than the partitions the team should ride out
    # (the fault matrix flies 30 s), short enough that a team that lost a member re-forms.
    hold_s: float = 45.0
    # m between the centroids of a team and of dropped members heard again, beyond which, in
    # Phases 3-4, they are not taken back: the centroid VL would jump by that over N, and the
    # formation re-forming across hundreds of metres left the mission area (133 m out).
    rejoin_m: float = 60.0


def mask_of(sysids: Iterable[int], team: Sequence[int]) -> int:
    """The bitmask of ``sysids`` over the mission's ``team.sysids`` order."""
    out = 0
    for s in sysids:
        i = team.index(s) if s in team else -1
        if 0 <= i < MAX_TEAM:
            out |= 1 << i
    return out


def members_of(mask: int, team: Sequence[int]) -> tuple[int, ...]:
    """The sysids a mask names."""
    return tuple(s for i, s in enumerate(team[:MAX_TEAM]) if mask >> i & 1)


# Every tick the masks name the same few sets, and mask_of and members_of are O(team) each.
@lru_cache(maxsize=256)
def _mask_of(sysids: frozenset[int], team: tuple[int, ...]) -> int:
    return mask_of(sysids, team)


@lru_cache(maxsize=256)
def _members_of(mask: int, team: tuple[int, ...]) -> tuple[int, ...]:
    return members_of(mask, team)


@dataclass(frozen=True, slots=True)
class TeamView:
    """This tick's agreed team as the phase manager uses it."""

    real: np.ndarray  # (K,) bool over the live peers handed in: members heard directly
    ghosts: tuple[int, ...]  # members kept though silent
    team: frozenset[int]  # T, the agent's own sysid among them
    quorate: bool  # the members heard (directly or through a peer) are a strict majority of T
    outsider: bool  # a joiner: peers heard, none of them takes it in
    team_mask: int
    heard_mask: int
    events: tuple[str, ...] = ()
    # Ghosts that no peer on this side hears either: the side does not change phase while one
    # is held (until heard again or dropped), so that a member cut off does not come back to a
    # formation that has flown on without it.
    unheard: tuple[int, ...] = ()


@dataclass
class _Offset:
    rel: np.ndarray  # (2,) position relative to the VL when last heard
    relv: np.ndarray  # (2,) velocity relative to the VL
    t: float
    beacon: bool  # relative to a fixed beacon (Phases 1-2), else to the team's centroid


@dataclass
class Membership:
    """One agent's agreed team. Call :meth:`update` every tick, :meth:`observe` after the VL."""

    sysid: int
    team_ids: tuple[int, ...]
    rules: Rules = field(default_factory=Rules)
    team: frozenset[int] = frozenset()
    known: frozenset[int] = frozenset()
    epoch: int | None = None
    last_heard: dict[int, float] = field(default_factory=dict)
    offsets: dict[int, _Offset] = field(default_factory=dict)

    @property
    def on(self) -> bool:
        return self.rules.enabled and len(self.team_ids) <= MAX_TEAM

    def update(
        self, now: float, phase: int, epoch: int, sysid: np.ndarray, peer_phase: np.ndarray,
        peer_epoch: np.ndarray, team_masks: np.ndarray, heard_masks: np.ndarray,
        own_pos: np.ndarray | None = None, peer_pos: np.ndarray | None = None,
    ) -> TeamView:
        """The team for this tick from the live peers (columns of the same length): their
        sysids, phases, epochs and published masks (-1 for a team mask not published: it takes
        everyone in; 0 for a heard mask not published), and where they are (ENU, m)."""
        ids = np.asarray(sysid, dtype=np.int64).tolist()
        heard_all = frozenset(ids) | {self.sysid}
        on_circle = peer_phase >= 1
        me = 1 << self.team_ids.index(self.sysid) if self.sysid in self.team_ids[:MAX_TEAM] else 0
        events: list[str] = []
        prev = self.team or frozenset((self.sysid,))
        if not self.on or phase <= 1:
            real = on_circle
            team = frozenset(s for s, ok in zip(ids, real.tolist(), strict=True) if ok) | {self.sysid}
            self.known = team
            self.epoch = epoch
            self.offsets.clear()
            for s in team:
                self.last_heard[s] = now
            return self._done(now, team, real, (), True, False, heard_all, events, prev)
        if epoch != self.epoch:
            # The epoch's known members: those of the last team that take this agent in, so that
            # a joiner that takes the epoch from the team does not make itself known by it.
            takes_me = {s for s, m in zip(ids, team_masks, strict=True) if int(m) & me or int(m) == -1}
            # An agent without a team of its own yet (a daemon restarted in flight, a joiner
            # launched after the go) knows only what its peers publish: those that take it in.
            # A restarted member is still in their teams (a ghost, within hold_s); a joiner in none.
            fresh = not self.team
            self.known = frozenset((frozenset(ids) if fresh else prev) & takes_me) | {self.sysid}
            if fresh:  # its last team is the one that holds it: not members "heard again" (rejoin_m)
                prev = self.known
            self.epoch = epoch
        known = self.known
        # A member still in the last epoch follows this one within a tick (the peer rule).
        same = peer_epoch <= epoch
        # A peer that publishes no team (a unit test's bare state) is taken as before.
        legacy = team_masks == -1
        # The per-peer rules on lists: a loop over numpy elements costs several times more.
        legacy_l = legacy.tolist()
        real_l = [(s in known or lg) and ok
                  for s, ok, lg in zip(ids, (same & on_circle).tolist(), legacy_l, strict=True)]
        back = [i for i, (s, ok, lg) in enumerate(zip(ids, real_l, legacy_l, strict=True))
                if ok and not lg and s not in prev]
        if back and phase >= 3 and own_pos is not None and peer_pos is not None:
            # Dropped members heard again: taken back only near the team (see Rules.rejoin_m).
            mine = [i for i, (s, ok) in enumerate(zip(ids, real_l, strict=True)) if ok and s in prev]
            here = np.vstack([np.asarray(own_pos[:2])[None, :], peer_pos[mine, :2]]).mean(axis=0)
            there = peer_pos[back, :2].mean(axis=0)
            if float(np.hypot(*(here - there))) > self.rules.rejoin_m:
                for i in back:
                    real_l[i] = False
        real = np.array(real_l, dtype=bool)
        direct = {s for s, ok in zip(ids, real_l, strict=True) if ok}
        relayed: set[int] = set()
        for s, hm in zip(ids, heard_masks.tolist(), strict=True):
            if s in direct and int(hm) > 0:
                relayed.update(_members_of(int(hm), self.team_ids))
        relayed = (relayed & known) - direct - {self.sysid}
        for s in direct | relayed:
            self.last_heard[s] = now
        ghosts = tuple(sorted(
            s for s in (prev & known) - direct - {self.sysid}
            if now - self.last_heard.get(s, -math.inf) <= self.rules.hold_s and s in self.offsets
        ))
        team = frozenset(direct) | set(ghosts) | {self.sysid}
        for s in sorted(prev - team):
            events.append(f"membership: {s} dropped after {self.rules.hold_s:g} s unheard")
        for s in sorted(team - prev):
            events.append(f"membership: {s} taken back")
        side = 1 + len(direct) + len(relayed & team)
        quorate = 2 * side > len(team)
        # Alone while peers of this epoch are heard that no team of ours takes in: a joiner, or a
        # member dropped and heard again too far from the team. It holds on the waiting circle.
        outsider = len(team) == 1 and bool(np.any(~real & same & on_circle & ~legacy))
        unheard = tuple(g for g in ghosts if g not in relayed)
        return self._done(now, team, real, ghosts, quorate, outsider, heard_all, events, prev, unheard)

    def _done(self, now: float, team: frozenset[int], real: np.ndarray, ghosts: tuple[int, ...], quorate: bool,
              outsider: bool, heard: frozenset[int], events: list[str], prev: frozenset[int],
              unheard: tuple[int, ...] = ()) -> TeamView:
        self.team = team
        for s in list(self.offsets):
            if s not in team:
                del self.offsets[s]
        return TeamView(np.asarray(real, dtype=bool), ghosts, team, quorate, outsider,
                        _mask_of(team, self.team_ids), _mask_of(heard, self.team_ids), tuple(events), unheard)

    def ghost_rows(self, now: float, ghosts: Sequence[int], centroid: bool, X: np.ndarray, V: np.ndarray,
                   beacon: tuple[float, float], omega0: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the ghosts are taken to be, given the members heard (rows ``X``, ``V``).

        About a beacon, a ghost goes on circling at omega0 from where it was last heard. About
        the centroid it keeps its offset from the VL, whose estimate then solves
        VL = (sum of the heard + sum of the ghosts at VL + offset) / N.
        """
        k = len(ghosts)
        G, W = np.empty((k, 2)), np.empty((k, 2))
        rigid = np.zeros(k, dtype=bool)
        for i, s in enumerate(ghosts):
            o = self.offsets[s]
            if o.beacon or not centroid:
                a = omega0 * (now - o.t) if o.beacon else 0.0
                c, sn = math.cos(a), math.sin(a)
                R = np.array([[c, -sn], [sn, c]])
                base = np.asarray(beacon) if o.beacon else X.mean(axis=0)
                G[i], W[i] = base + R @ o.rel, R @ o.relv
            else:
                rigid[i] = True
        if rigid.any():
            n_free = len(X) + int((~rigid).sum())
            rel = np.array([self.offsets[s].rel for s, r in zip(ghosts, rigid, strict=True) if r])
            relv = np.array([self.offsets[s].relv for s, r in zip(ghosts, rigid, strict=True) if r])
            vl = (X.sum(axis=0) + G[~rigid].sum(axis=0) + rel.sum(axis=0)) / n_free
            vlv = (V.sum(axis=0) + W[~rigid].sum(axis=0) + relv.sum(axis=0)) / n_free
            G[rigid], W[rigid] = vl + rel, vlv + relv
        return G, W

    def observe(self, now: float, sysids: Sequence[int], X: np.ndarray, V: np.ndarray, vl_pos: np.ndarray,
                vl_vel: np.ndarray, beacon: bool, heard: frozenset[int]) -> None:
        """Remember where each member heard this tick is relative to the VL (a ghost's offset)."""
        if not self.on:
            return
        # One subtraction for the whole team; each offset is a row of it (never written to).
        rel, relv = X - vl_pos, V - vl_vel
        for i, s in enumerate(sysids):
            if s in heard:
                self.offsets[s] = _Offset(rel[i], relv[i], now, beacon)
