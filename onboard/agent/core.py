"""One agent's whole decision per tick: phase manager -> controller -> anti-collision -> commands.

Pure: the daemon (real MAVLink and Zenoh) and the lockstep simulator (in-process vehicles and
an in-memory bus) both call ``AgentCore.step`` with the time and the states, and carry out the
MAVLink commands it returns. Nothing here opens a socket or reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from onboard.agent.interface import Action, AttitudeTarget, OwnState, guided_command
from onboard.agent.phases import (
    Decision,
    Flag,
    Kinematics,
    Order,
    PeerState,
    Phase,
    PhaseManager,
    extrapolated,
    live_peers,
)
from onboard.agent.takeoff import TakeoffSequencer, TakeoffState
from onboard.law import coordination as co
from onboard.law.anticollision import avoidance_acceleration
from onboard.law.commands import CommandBudget, GuidedCommand, TurnEfficiency, acceleration_to_command
from onboard.law.wind import WindEstimator, ground_speed
from onboard.mission import Mission
from protocol.ardupilot import PlaneMode


@dataclass(frozen=True, slots=True)
class Tick:
    decision: Decision
    acc: np.ndarray  # coordination + anti-collision, ENU m/s²
    avoid: np.ndarray  # the anti-collision part
    command: GuidedCommand | None
    actions: tuple[Action, ...]
    commanding: bool  # False while the core holds off (Phase 0, not in GUIDED)
    turn_eff: float = 1.0  # the TurnEfficiency estimate the roll was asked with
    vel: tuple[float, float, float] | None = None  # the velocity the laws flew (filtered), ENU m/s


@dataclass
class AgentCore:
    """The daemon's core for one agent, also run verbatim by the lockstep simulator."""

    mission: Mission
    sysid: int
    manager: PhaseManager = field(init=False)
    sequencer: TakeoffSequencer = field(init=False)
    budget: CommandBudget = field(init=False)
    wind: WindEstimator = field(init=False)
    turn: TurnEfficiency = field(init=False)
    _last_mode: int | None = None
    _vel_f: tuple[float, float, float, float] | None = None  # (t, ve, vn, vu) of the velocity filter

    def __post_init__(self) -> None:
        if self.sysid not in self.mission.team.sysids:
            raise ValueError(f"sysid {self.sysid} is not in team.sysids {list(self.mission.team.sysids)}")
        self.manager = PhaseManager(self.mission, self.sysid)
        self.sequencer = TakeoffSequencer(self.mission, self.sysid)
        self.budget = CommandBudget(self.mission.autopilot)
        self.wind = WindEstimator(tau=self.mission.wind.filter_s)
        self.turn = TurnEfficiency()

    def step(
        self, now: float, own: OwnState, peers: list[PeerState],
        command: Order | None = None,
    ) -> Tick:
        m = self.mission
        actions: list[Action] = []
        takeoff_done = False
        if self.manager.phase == Phase.TAKEOFF:
            # Only the sequencer's first decision reads it (restart in flight): not every tick.
            team_flying = self.sequencer.state == TakeoffState.WAIT_POSITION and any(
                p.phase >= Phase.WAIT and p.age <= m.peers.timeout and p.sysid != self.sysid for p in peers)
            acts, takeoff_done = self.sequencer.step(now, own, team_flying)
            actions.extend(acts)
        if own.mode != self._last_mode:
            self.budget.reset()  # a mode change clears ArduPlane's GUIDED overrides
            self._last_mode = own.mode
        w = self.wind.update(now, own.vel, own.airspeed, own.heading, own.wind, own.flying)
        by_roll = m.autopilot.lateral == "roll"
        # With the roll forced, the turn is judged on the air velocity's course (ground velocity
        # less the wind estimate), not on the nose: ArduPlane's airframe slips in a turn, and its
        # heading swings with every roll change (adverse yaw), which fed back into the roll asked.
        air = (own.vel[0] - w[0], own.vel[1] - w[1], own.vel[2]) if self.wind.valid else own.vel
        air_course = math.atan2(air[0], air[1]) if math.hypot(air[0], air[1]) >= 3.0 else None
        self.turn.update(now, air_course if by_roll else own.heading, own.roll, own.airspeed, own.flying)
        V0 = self._nominal_speed()
        self.manager.ground_speed = V0
        # The turn efficiency above is judged on the raw velocity, and so is the anti-collision's
        # closest approach (a lagged velocity let two aircraft on one layer close to 7 m); the
        # laws fly the filtered one.
        raw_vel = own.vel
        vel = self._filtered_velocity(now, own)
        air = (vel[0] - w[0], vel[1] - w[1], vel[2]) if self.wind.valid else vel
        kin = Kinematics(own.pos, vel)
        d = self.manager.step(now, kin, peers, command, takeoff_done)
        zero = np.zeros(2)
        if d.phase == Phase.TAKEOFF or own.mode != PlaneMode.GUIDED or not own.position_valid:
            # Not ours to fly: Phase 0 is the autopilot's, and a pilot's or a failsafe's mode
            # change is respected rather than fought.
            flags = int(d.flags | (Flag.HOLD if d.phase != Phase.TAKEOFF else 0))
            if flags != d.flags:
                d = replace(d, flags=flags)
            return Tick(d, zero, zero, None, tuple(actions), False, self.turn.value)

        s = d.setting
        k = s.members.index(self.sysid)
        pat = co.pattern(s.N, s.M, m.gains.K_pattern)
        constraint = None
        if s.constraint is not None:
            constraint = (s.members.index(s.constraint[0]), s.constraint[1])
        # The phase manager's polar state and p_m are those of this very team and VL.
        acc = co.accelerations(
            d.team_pos, d.team_vel, d.vl.pos, d.vl.vel, d.vl.acc, M=s.M, K=pat.K, r0=s.r0,
            omega0=s.omega0, gains=m.gains, constraint=constraint, simplified=m.gains.simplified,
            agents=[k], polar_state=None if d.cache is None else d.cache.polar,
            p=None if d.cache is None else d.cache.order,
        )[0]
        if s.M > 1 and len(s.members) > 1:
            pol = d.cache.polar if d.cache is not None else co.polar(d.team_pos - d.vl.pos, d.team_vel - d.vl.vel)
            acc = acc + co.tie_break_acceleration(float(pol[0][k]), pol[1], k, pat.K_max, m.gains.K_theta)
        if s.omega0 != 0.0:
            if m.gains.simplified:
                acc = _turn_feedforward(acc, d.team_pos[k] - d.vl.pos, d.team_vel[k] - d.vl.vel, s.omega0)
            acc = _turn_back(acc, d.team_pos[k] - d.vl.pos, np.asarray(vel[:2]) - d.vl.vel, s.omega0,
                             V0, m.autopilot.tau_course)
        if d.cache is not None and d.cache.peer_pos is not None:
            others, others_vel = d.cache.peer_pos, d.cache.peer_vel
        else:
            live = live_peers(peers, self.sysid, m.peers.timeout)
            others = np.array([extrapolated(p) for p in live])
            others_vel = np.array([p.kin.vel for p in live])
        sf = m.safety
        avoid = (
            avoidance_acceleration(own.pos, others, sf.radius, sf.gain, vertical_margin=sf.vertical_margin,
                                   own_vel=raw_vel, others_vel=others_vel, horizon=sf.horizon_s)
            if len(others) else zero
        )
        total = acc + avoid
        cmd = acceleration_to_command(
            total, air if by_roll else vel, own.airspeed, m.origin.alt + m.altitude_of(self.sysid), m.envelope,
            m.autopilot, None if by_roll else own.heading, self.turn.value,
        )
        for kind in self.budget.due(cmd, now, course=not by_roll):
            actions.append(guided_command(kind, cmd))
        if by_roll:
            actions.append(AttitudeTarget(cmd.roll))
        return Tick(d, total, avoid, cmd, tuple(actions), True, self.turn.value, vel)

    def _filtered_velocity(self, now: float, own: OwnState) -> tuple[float, float, float]:
        """The velocity the laws fly on: ``own.vel`` low-passed over ``autopilot.velocity_filter_s``.

        The filter restarts after a gap in the telemetry (over 0.5 s) and on the ground."""
        tau = self.mission.autopilot.velocity_filter_s
        last = self._vel_f
        v = (float(own.vel[0]), float(own.vel[1]), float(own.vel[2]))
        if tau > 0.0 and last is not None and 0.0 < now - last[0] <= 0.5 and own.flying:
            a = 1.0 - math.exp(-(now - last[0]) / tau)
            v = (last[1] + (v[0] - last[1]) * a, last[2] + (v[1] - last[2]) * a, last[3] + (v[2] - last[3]) * a)
        self._vel_f = (now, *v)
        return v

    def _nominal_speed(self) -> float:
        """Table I's V0 for the estimated wind: on every course its airspeed keeps the
        mission's margin inside the envelope (onboard/law/wind.py); the mission's V0 in calm air."""
        m = self.mission
        if not m.wind.adapt_speed or not self.wind.valid:
            return m.V0
        e = m.envelope
        return ground_speed(m.V0, self.wind.speed, e.airspeed_min, e.airspeed_max, m.wind.airspeed_margin)


def _turn_feedforward(acc: np.ndarray, rel: np.ndarray, vrel: np.ndarray, omega0: float) -> np.ndarray:
    """The circling feedforward of the simplified law, -|X_k'|·omega0 along e_r (Section IV-B),
    asked as a turn at omega0 instead: omega0 x X_k', normal to the velocity.

    On the circle the two are the same vector. Off it, the radial one has a component along the
    velocity, which a fixed wing can only fly as a change of airspeed: on ArduPlane, whose radius
    breathes by +-1.5 m in every roll, each inward swing of 6 deg asked for +0.7 m/s² along the
    track (+2 m/s of airspeed) and the aircraft sped up to 20-23 m/s on a 60 m circle flown at
    15 m/s. The turn at omega0 asks nothing along the track.
    """
    r = float(np.hypot(rel[0], rel[1]))
    if r < 1e-6:
        return acc
    speed = float(np.hypot(vrel[0], vrel[1]))
    radial = -speed * omega0 * rel / r
    turn = omega0 * np.array([-vrel[1], vrel[0]])
    return acc - radial + turn


def _turn_back(acc: np.ndarray, rel: np.ndarray, vrel: np.ndarray, omega0: float, V0: float,
               tau: float) -> np.ndarray:
    """An agent circling the wrong way round cannot brake through zero as the double integrator
    of law (3) would: ask for the tangent in the circling direction instead, which turns it."""
    if (rel[0] * vrel[1] - rel[1] * vrel[0]) * omega0 >= 0.0:
        return acc
    r = float(np.hypot(rel[0], rel[1]))
    if r < 1e-6:
        return acc
    sgn = 1.0 if omega0 > 0 else -1.0
    tangent = sgn * np.array([-rel[1], rel[0]]) / r
    return (V0 * tangent - vrel) / tau
