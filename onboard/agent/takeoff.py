"""Phase 0, the take-off, by the autopilot's own procedure: TAKEOFF mode, arm, climb, GUIDED to WP0.

Pure, like the core that runs it: it reads :class:`~onboard.agent.interface.OwnState` and returns
the MAVLink commands to send. What ArduPlane does meanwhile (TKOFF_ALT, the full-throttle climb,
the arming refusals after boot) is in docs/design.md ("The aircraft interface: ArduPlane GUIDED", **Take-off**).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from onboard.agent.interface import MavCommand, OwnState, set_mode
from onboard.mission import Mission
from protocol.ardupilot import MavCmd, MavFrame, PlaneMode


class TakeoffState(StrEnum):
    """Where the sequencer is: each state ends when the autopilot shows the next one began."""

    WAIT_POSITION = "wait_position"  # no valid position yet
    TAKEOFF = "takeoff"  # asking TAKEOFF mode, then arming
    CLIMB = "climb"  # the autopilot climbs to TKOFF_ALT
    GOTO_WP0 = "goto_wp0"  # DO_REPOSITION to WP0 at the layer, then V0
    REJOIN = "rejoin"  # restarted in flight with the team flying: GUIDED where it is, no WP0 leg
    DONE = "done"  # on WP0's circle: Phase 0 is over


@dataclass
class TakeoffSequencer:
    """Phase 0 by the autopilot's own procedure: TAKEOFF mode, arm, climb, GUIDED to WP0."""

    mission: Mission
    sysid: int
    retry_s: float = 1.5
    # Within this of its layer the climb is over. Nearer than the layers' spacing: an aircraft
    # heading for WP0 below its layer would cross the layer of one already circling there.
    climb_margin: float = 3.0
    min_climb: float = 20.0  # m: below this the climb is not over, whatever the autopilot's TKOFF_ALT
    level_s: float = 3.0  # s of level flight above min_climb: the autopilot's TKOFF_ALT is reached
    wp0_radius: float = 20.0
    state: TakeoffState = TakeoffState.WAIT_POSITION
    _last_try: float = -math.inf
    _repositioned: bool = False  # DO_REPOSITION to WP0 sent at least once
    _slowed: bool = False  # the airspeed is down to V0 after the full-throttle climb
    _level_since: float | None = None
    _airborne_since: float | None = None
    # s an aircraft found airborne at start-up waits for its team's states before it decides
    # between rejoining them and flying to WP0.
    rejoin_wait_s: float = 3.0

    def step(self, now: float, own: OwnState, team_flying: bool = False) -> tuple[list[MavCommand], bool]:
        """Commands to send now, and whether Phase 0 is over (the aircraft is at WP0, or
        rejoins a team already flying). ``team_flying``: a live peer is past Phase 0."""
        m = self.mission
        layer = m.altitude_of(self.sysid)
        if self.state == TakeoffState.WAIT_POSITION:
            if not own.position_valid:
                return [], False
            airborne = own.armed and own.flying and own.pos[2] > 10.0
            if airborne and not team_flying:
                # Restarted in flight: the team's states may take a moment to arrive (Zenoh
                # opens after the autopilot is heard); until then the aircraft flies on in
                # whatever mode it was left (LOITER, RTL), then goes to WP0 if nobody is flying.
                self._airborne_since = now if self._airborne_since is None else self._airborne_since
                if now - self._airborne_since < self.rejoin_wait_s:
                    return [], False
            if airborne:
                # A daemon restarted in flight: not through Phase 0 again. With the team flying
                # it takes GUIDED where it is and the team's phase and epoch (the phase
                # manager's agreement rule); the team then takes it back, or holds it on the
                # waiting circle if it is far (onboard/agent/membership.py). Alone: to WP0.
                self.state = TakeoffState.REJOIN if team_flying else TakeoffState.GOTO_WP0
            else:
                self.state = TakeoffState.TAKEOFF
        retry = now - self._last_try >= self.retry_s
        out: list[MavCommand] = []
        if self.state == TakeoffState.REJOIN:
            if own.mode == PlaneMode.GUIDED:
                self.state = TakeoffState.DONE
            elif retry:
                self._last_try = now
                out.append(set_mode(PlaneMode.GUIDED))
            return out, self.state == TakeoffState.DONE
        if self.state == TakeoffState.TAKEOFF:
            if own.armed and own.mode == PlaneMode.TAKEOFF:
                self.state = TakeoffState.CLIMB
            elif retry:
                self._last_try = now
                if own.mode != PlaneMode.TAKEOFF:
                    out.append(set_mode(PlaneMode.TAKEOFF))
                else:
                    out.append(MavCommand(MavCmd.COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0)))
        if self.state == TakeoffState.CLIMB:
            # TAKEOFF climbs to the autopilot's TKOFF_ALT, which may sit below our layer: once
            # it levels off there, go on (DO_REPOSITION then takes the aircraft to its layer).
            level = own.pos[2] >= self.min_climb and abs(own.vel[2]) < 0.5
            self._level_since = (self._level_since if self._level_since is not None else now) if level else None
            levelled = self._level_since is not None and now - self._level_since >= self.level_s
            if own.pos[2] >= layer - self.climb_margin or levelled:
                self.state = TakeoffState.GOTO_WP0
                retry = True
        if self.state == TakeoffState.GOTO_WP0:
            wp0 = m.waiting.wp0
            if own.mode == PlaneMode.GUIDED and self._repositioned and not self._slowed and retry:
                # TAKEOFF climbs at full throttle and the reposition loiters at the cruise speed:
                # ArduPlane reached WP0 at 26-27 m/s, and its circle overshot by 170 m. Arrive at V0.
                self._last_try = now
                self._slowed = own.airspeed <= m.V0 + 2.0
                out.append(MavCommand(MavCmd.GUIDED_CHANGE_SPEED, (0.0, m.V0, 0.0, 0, 0, 0, 0)))
            if own.mode == PlaneMode.GUIDED and self._repositioned:
                # The autopilot circles WP0 at R0 once there: arriving on that circle is arriving.
                reach = m.waiting.R0 + self.wp0_radius
                if math.hypot(own.pos[0] - wp0.east, own.pos[1] - wp0.north) <= reach:
                    self.state = TakeoffState.DONE
            elif retry:
                self._last_try = now
                self._repositioned = True
                lat, lon, _ = m.origin.to_geodetic(wp0.east, wp0.north, 0.0)
                ccw = 1.0 if m.waiting.direction > 0 else 0.0
                out.append(MavCommand(
                    MavCmd.DO_REPOSITION, (-1.0, 1.0, m.waiting.R0, ccw, lat, lon, m.origin.alt + layer),
                    is_int=True, frame=MavFrame.GLOBAL_INT,
                ))
        return out, self.state == TakeoffState.DONE
