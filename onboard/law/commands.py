"""From the controller's 2-D acceleration to the autopilot's airspeed, course and altitude.

Integrating the acceleration open-loop into a velocity command drifts (Euler steps of a
rotating vector inflate the speed, and the autopilot's lag feeds back through the heading), so
the conversion is made about the *measured* velocity, over the autopilot's response times:
the along-track part changes the airspeed by a_t·tau_speed, and the course is that of the
velocity asked for tau_course ahead (a turn rate of a_n/V for small accelerations, a turn at the
bank limit when the law asks to reverse). Every command is clipped to the envelope.

In wind the aircraft flies its *air* velocity u = v - w, and a constant wind leaves du/dt equal
to the law's ground-frame acceleration. So when the heading is known the conversion is made
about u: the airspeed changes at the acceleration's component along the heading, and the
autopilot is given the heading of u + acc·tau_course (GUIDED_CHANGE_HEADING type 1). Asking
for a course over ground instead would leave the turn to the autopilot's course loop, whose
course rate per degree of error scales with airspeed/groundspeed: 0.7 downwind and 1.3 upwind
in 5 m/s at 16 m/s, which drifted the circles by 10 m. In calm air both are the same command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any

from onboard.law.coordination import Vector
from onboard.mission import AutopilotSettings, Envelope, G


class Setpoint(StrEnum):
    """The three setpoints of a GUIDED command, each sent as its own MAVLink command."""

    AIRSPEED = "airspeed"
    COURSE = "course"
    ALTITUDE = "altitude"


@dataclass(frozen=True, slots=True)
class GuidedCommand:
    """What ArduPlane GUIDED takes: MAV_CMD_GUIDED_CHANGE_SPEED / _HEADING / _ALTITUDE."""

    airspeed: float  # m/s
    course_deg: float  # course over ground, compass degrees in [0, 360) (the heading if `heading`)
    lateral_accel: float  # m/s², the turn's limit (sets the bank)
    altitude: float  # m above the mission origin
    heading: bool = False  # course_deg is the airframe's heading (GUIDED_CHANGE_HEADING p1 = 1)
    # The bank that gives the asked lateral acceleration now (rad, positive right wing down):
    # what SET_ATTITUDE_TARGET forces when the mission's autopilot.lateral is "roll".
    roll: float = 0.0


def compass_deg(vx_east: float, vy_north: float) -> float:
    """Compass course (deg, [0, 360)) of an ENU velocity."""
    return _deg360(math.degrees(math.atan2(vx_east, vy_north)))


def _deg360(a: float) -> float:
    """a in [0, 360): a % 360 can round to exactly 360.0, which ArduPlane DENIES."""
    c = a % 360.0
    return 0.0 if c >= 360.0 else c


def acceleration_to_command(
    acc: Vector, vel: Vector, airspeed: float, altitude: float,
    envelope: Envelope, link: AutopilotSettings, heading: float | None = None,
    turn_efficiency: float = 1.0,
) -> GuidedCommand:
    """Convert the horizontal acceleration ``acc`` (ENU m/s²) into a GUIDED command.

    ``vel`` is the measured ground velocity (ENU m/s), ``airspeed`` the measured airspeed,
    ``heading`` the airframe's true heading (rad clockwise from north) when known: then the
    conversion is about the air velocity and the command is a heading (see the module).
    ``turn_efficiency`` is the lateral acceleration the airframe gets per g·tan(bank)
    (:class:`TurnEfficiency`); the roll is asked for the acceleration normal to the velocity.
    """
    vx, vy = float(vel[0]), float(vel[1])
    V = math.hypot(vx, vy)
    ax, ay = float(acc[0]), float(acc[1])
    as_heading = heading is not None and airspeed >= 1.0
    if as_heading and heading is not None:  # (as_heading implies the heading)
        # The air velocity; its horizontal part (the climb is not the wind's).
        Va = math.sqrt(max(airspeed * airspeed - float(vel[2]) ** 2, 1.0)) if len(vel) > 2 else airspeed
        vx, vy, V = Va * math.sin(heading), Va * math.cos(heading), Va
    if V < 1.0:  # no meaningful track yet: fly at the envelope's middle along the acceleration
        course = compass_deg(ax, ay) if math.hypot(ax, ay) > 0 else 0.0
        mid = 0.5 * (envelope.airspeed_min + envelope.airspeed_max)
        return GuidedCommand(mid, course, envelope.max_lateral_accel, altitude)
    tx, ty = vx / V, vy / V
    a_t = ax * tx + ay * ty
    a_n = tx * ay - ty * ax  # left (counter-clockwise) positive
    bank_max = math.radians(envelope.max_bank_deg)
    eff = max(turn_efficiency, 0.1)
    roll = -math.atan(a_n / (G * eff))
    roll = min(max(roll, -bank_max), bank_max)
    # The turn first: when the bank limit cannot give a_n, the turn rate a_n/V is still had by
    # flying slower (at V·a_max/|a_n|). On ArduPlane (0.75 of g·tan(bank)) a 20 m/s splay
    # manoeuvre could not hold R0 = 60 m at 35 deg: the circle swelled to 75 m and the phase
    # law chased its own radial error.
    a_max = eff * envelope.max_lateral_accel
    turn_cap = V * a_max / abs(a_n) if abs(a_n) > a_max else math.inf
    speed = min(max(min(airspeed + a_t * link.tau_speed, turn_cap), envelope.airspeed_min), envelope.airspeed_max)
    # The course of the velocity asked for one course-response time ahead. For small
    # accelerations this is a turn rate of a_n/V; when the law asks to reverse (a fixed wing
    # cannot brake through zero) it is a turn at the bank limit towards the asked velocity.
    # The angle of that velocity, atan(a_n·tau/V), falls short of the a_n·tau/V a course loop
    # of time constant tau needs to turn at a_n/V once a_n·tau/V nears 1: the slow downwind
    # leg of a circle in wind (16 m/s over ground at 11 m/s of airspeed) got 78 % of its turn,
    # so the larger of the two is asked.
    dx, dy = vx + ax * link.tau_course, vy + ay * link.tau_course
    cross = tx * dy - ty * dx  # a_n·tau
    dpsi = math.atan2(cross, tx * dx + ty * dy)  # left positive, in (-pi, pi]
    if abs(cross) / V > abs(dpsi):
        dpsi = cross / V
    w_max = envelope.max_turn_rate(V)
    dpsi = min(max(dpsi, -w_max * link.tau_course), w_max * link.tau_course)
    course_math = math.atan2(ty, tx) + dpsi
    course = _deg360(90.0 - math.degrees(course_math))
    return GuidedCommand(speed, course, envelope.max_lateral_accel, altitude, as_heading, roll)


@dataclass
class TurnEfficiency:
    """How much of a coordinated turn's g·tan(bank) the airframe really gets, learnt in flight.

    Measured on ArduPlane SITL (plane model, forced roll in GUIDED): 25 deg of bank at 15.3 m/s
    turned at 12.5 deg/s where g·tan(bank)/V gives 17.1, i.e. 0.73 of it (0.75 at 20 deg). The
    stub's ideal airframe gets 1. The estimate is the ratio of two first-order filters of
    ``tau`` seconds, of the turn's lateral acceleration V·psi_dot and of g·tan(phi): a ratio of
    samples would be biased by any roll oscillation (psi_dot lags phi, and the ratio blows up as
    phi crosses small values). Only turns whose filtered g·tan(phi) exceeds that of ``min_bank``
    update it, bounded to [``lo``, ``hi``] so that nothing can ask for an absurd bank.
    """

    tau: float = 10.0
    lo: float = 0.5
    hi: float = 1.3
    min_bank: float = math.radians(8.0)
    value: float = 1.0
    _last: tuple[float, float] | None = None  # (t, course)
    _lat: float = 0.0  # filtered V·psi_dot, m/s²
    _ideal: float = 0.0  # filtered g·tan(phi), m/s²

    def update(self, now: float, heading: float | None, roll: float | None, airspeed: float,
               flying: bool = True) -> float:
        """Fold in the course (or heading) ``heading`` (rad) and ``roll`` (rad) at ``now``."""
        if heading is None or roll is None or not flying or airspeed < 5.0 or not math.isfinite(roll):
            self._last = None
            return self.value
        last, self._last = self._last, (now, heading)
        if last is None:
            return self.value
        dt = now - last[0]
        if not 0.02 <= dt <= 0.5:
            return self.value
        psi_dot = ((heading - last[1] + math.pi) % (2.0 * math.pi) - math.pi) / dt
        a = 1.0 - math.exp(-dt / self.tau)
        lat, ideal = airspeed * psi_dot, G * math.tan(roll)
        if not (math.isfinite(lat) and math.isfinite(ideal)):
            return self.value
        self._lat += (lat - self._lat) * a
        self._ideal += (ideal - self._ideal) * a
        if abs(self._ideal) >= G * math.tan(self.min_bank) and self._lat * self._ideal > 0.0:
            self.value = min(max(self._lat / self._ideal, self.lo), self.hi)
        return self.value


@dataclass(frozen=True, slots=True)
class Sent:
    """The last command of each kind put on the link, and when."""

    airspeed: float | None = None
    course_deg: float | None = None
    altitude: float | None = None
    heading: bool = False  # course_deg was sent as a heading
    t_airspeed: float = -math.inf
    t_course: float = -math.inf
    t_altitude: float = -math.inf


class CommandBudget:
    """Sends a command only when it changes beyond a deadband, and within a link budget.

    A token bucket holds at most one second of the budget; a changed value waits for a token,
    the largest relative change first. A value unchanged for ``refresh_s`` is sent again so that a
    lost COMMAND does not leave the autopilot on a stale setpoint.
    """

    def __init__(self, link: AutopilotSettings, refresh_s: float = 3.0) -> None:
        self.link = link
        self.refresh_s = refresh_s
        self.sent = Sent()
        # At least one whole token fits, or a budget under 1/s would never send anything.
        self._capacity = max(1.0, link.max_commands_per_s)
        self._tokens = self._capacity
        self._t_last: float | None = None

    def due(self, cmd: GuidedCommand, now: float, course: bool = True) -> list[Setpoint]:
        """The setpoints to send now; marks them as sent.

        ``course`` False leaves the course out (the turn is forced by roll instead)."""
        link = self.link
        if self._t_last is not None:
            dt = max(0.0, now - self._t_last)
            self._tokens = min(self._capacity, self._tokens + dt * link.max_commands_per_s)
        self._t_last = now
        s = self.sent
        wants: list[tuple[float, Setpoint]] = []

        def need(old: float | None, new: float, band: float, t_old: float, wrap: bool) -> float:
            if old is None:
                return math.inf
            diff = abs((new - old + 180.0) % 360.0 - 180.0) if wrap else abs(new - old)
            if diff > band:
                return diff / band
            return 0.5 if now - t_old >= self.refresh_s else 0.0

        # A switch between course and heading is a new setpoint whatever the angles.
        course_old = s.course_deg if cmd.heading == s.heading else None
        for kind, old, new, band, t_old, wrap in (
            (Setpoint.COURSE, course_old, cmd.course_deg, link.deadband_course_deg, s.t_course, True),
            (Setpoint.AIRSPEED, s.airspeed, cmd.airspeed, link.deadband_speed, s.t_airspeed, False),
            (Setpoint.ALTITUDE, s.altitude, cmd.altitude, link.deadband_alt, s.t_altitude, False),
        ):
            if kind == Setpoint.COURSE and not course:
                continue
            score = need(old, new, band, t_old, wrap)
            if score > 0:
                wants.append((score, kind))
        wants.sort(reverse=True)
        out: list[Setpoint] = []
        for _, kind in wants:
            if self._tokens < 1.0:
                break
            self._tokens -= 1.0
            out.append(kind)
        if out:
            upd: dict[str, Any] = {}
            if Setpoint.COURSE in out:
                upd.update(course_deg=cmd.course_deg, t_course=now, heading=cmd.heading)
            if Setpoint.AIRSPEED in out:
                upd.update(airspeed=cmd.airspeed, t_airspeed=now)
            if Setpoint.ALTITUDE in out:
                upd.update(altitude=cmd.altitude, t_altitude=now)
            self.sent = replace(s, **upd)
        return out

    def reset(self) -> None:
        """Forget what was sent (after a mode change the autopilot forgets its overrides)."""
        self.sent = Sent()
