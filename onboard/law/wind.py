"""The wind, as one agent's core sees it, and what it does to the airspeed envelope.

The coordination laws of Section II are written in the inertial (ground) frame: a constant
wind changes neither the limit cycle (4) nor the accelerations the laws ask for. It changes
what the aircraft must *fly* to produce them: the autopilot holds an airspeed, and the
airspeed needed for a ground velocity v is |v - w|. So the wind enters in two places:

- the conversion of the law's acceleration into an airspeed command (onboard/law/commands.py):
  the airspeed changes by the acceleration's component along the *air* velocity, not the
  ground velocity;
- the nominal ground speed V0 = |omega0|·R0 of Table I (circles of Phases 1-3, the VL on
  the route in Phase 4): on any course the airspeed it needs lies in [V0 - W, V0 + W], which
  must fit the envelope with a control margin. The paper's V0 = 15 m/s in a 5 m/s wind puts
  the downwind leg at 10 m/s, AIRSPEED_MIN itself, with no authority left to slow down.

Pure: time and states are arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec2 = tuple[float, float]


def air_velocity(airspeed: float, heading: float, climb: float = 0.0) -> Vec2:
    """(east, north) air velocity of an aircraft at ``heading`` (rad, clockwise from north).

    ``climb`` (m/s) takes the vertical part out of the airspeed: at 15 m/s and 4 m/s of
    climb the horizontal airspeed is 14.5 m/s, which would otherwise read as 0.5 m/s of wind.
    """
    v_h = math.sqrt(max(airspeed * airspeed - climb * climb, 0.0))
    return (v_h * math.sin(heading), v_h * math.cos(heading))


def wind_from_meteo(speed: float, direction_from_deg: float) -> Vec2:
    """(east, north) velocity of the air mass for a wind *from* ``direction_from_deg``.

    The convention of MAVLink's WIND message (ArduPilot) and of METAR reports.
    """
    d = math.radians(direction_from_deg)
    return (-speed * math.sin(d), -speed * math.cos(d))


def speed_window(wind_speed: float, airspeed_min: float, airspeed_max: float, margin: float) -> Vec2:
    """The ground speeds V whose airspeed fits [min + margin, max - margin] on *every* course.

    On a course with the wind behind, the airspeed is V - W; against it, V + W. So
    V in [min + margin + W, max - margin - W]; empty (lo > hi) when the wind is too strong
    for a circle flown at constant ground speed.
    """
    return (airspeed_min + margin + wind_speed, airspeed_max - margin - wind_speed)


def ground_speed(V0: float, wind_speed: float, airspeed_min: float, airspeed_max: float,
                 margin: float) -> float:
    """The nominal ground speed to fly in this wind: V0 if it fits every course, else the
    nearest that does; the window's middle if none does (the envelope is then shared out
    evenly: both the downwind and the upwind leg keep the same, smaller, margin)."""
    lo, hi = speed_window(wind_speed, airspeed_min, airspeed_max, margin)
    if lo > hi:
        return 0.5 * (lo + hi)
    return min(max(V0, lo), hi)


@dataclass
class WindEstimator:
    """Low-passed wind (ENU m/s, where the air mass goes).

    Each tick it takes the autopilot's own estimate when the daemon has one (ArduPilot's
    WIND message), else ground velocity minus air velocity along the heading (what the
    autopilot's estimator does, from ATTITUDE.yaw and the airspeed), else nothing. The
    filter (``tau`` s) is long beside a circling period: the wind is a slow quantity and the
    nominal ground speed follows it, so it must not beat with every GPS velocity fix.
    """

    tau: float = 20.0
    min_airspeed: float = 3.0  # below this (on the ground, launching) heading says nothing
    value: Vec2 = (0.0, 0.0)
    valid: bool = False
    _t: float | None = None

    def update(self, now: float, vel: tuple[float, float, float], airspeed: float,
               heading: float | None, wind: Vec2 | None = None, flying: bool = True) -> Vec2:
        """Fold in one sample; returns the filtered wind (zero until the first sample)."""
        sample: Vec2 | None = None
        if wind is not None:
            sample = (float(wind[0]), float(wind[1]))
        elif heading is not None and flying and airspeed >= self.min_airspeed:
            ae, an = air_velocity(airspeed, heading, vel[2])
            sample = (vel[0] - ae, vel[1] - an)
        if sample is None or not all(math.isfinite(x) for x in sample):
            return self.value
        if not self.valid:
            self.value, self.valid, self._t = sample, True, now
            return self.value
        dt = max(now - (self._t if self._t is not None else now), 0.0)
        self._t = now
        a = 1.0 - math.exp(-dt / self.tau) if self.tau > 0 else 1.0
        self.value = (self.value[0] + a * (sample[0] - self.value[0]),
                      self.value[1] + a * (sample[1] - self.value[1]))
        return self.value

    @property
    def speed(self) -> float:
        return math.hypot(*self.value)
