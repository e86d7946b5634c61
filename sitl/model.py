"""Pure kinematic fixed-wing model: no IO, no clock, time is passed in as ``dt``.

State is kept in a local flat frame about the home point (north/east metres, altitude
AMSL metres); conversion to geodetic coordinates is done with :mod:`pymap3d` by
:meth:`FixedWingModel.geodetic`. The model is deliberately simple but exposes the
control problems a real fixed-wing has:

* airspeed follows its command with a first-order lag and is clamped to
  ``[airspeed_min, airspeed_max]`` (it cannot hover, it cannot be made arbitrarily fast);
* turns are coordinated: the bank angle follows its command at a limited roll rate and is
  clamped to ``bank_max``; the turn rate is ``g·tan(bank)/V`` (so the radius is
  ``V²/(g·tan bank)``);
* the climb rate follows its command with a short lag and is clamped to
  ``[-sink_max, climb_max]``;
* the ground velocity is the air velocity plus a constant wind;
* GPS fixes carry white Gaussian noise drawn from a seeded :class:`numpy.random.Generator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d

G = 9.80665  # m/s², standard gravity


@dataclass(slots=True)
class ModelParams:
    """Envelope and response times of the airframe (SI units, angles in radians)."""

    airspeed_min: float = 10.0  # m/s; below this the wing stalls, so the model never goes under
    airspeed_max: float = 30.0  # m/s
    airspeed_tau: float = 3.0  # s; 22 -> 28 m/s in ~10 s, as measured on ArduPlane SITL
    bank_max: float = math.radians(45.0)  # ArduPlane ROLL_LIMIT_DEG default
    bank_rate_max: float = math.radians(60.0)  # rad/s, roll-in rate
    climb_max: float = 4.0  # m/s; ArduPlane SITL climbs ~3-4 m/s for an altitude step
    sink_max: float = 4.0  # m/s
    climb_tau: float = 1.0  # s, lag of the vertical speed on its command
    takeoff_accel: float = 3.0  # m/s², ground roll acceleration
    # Turn rate per g·tan(bank)/V: 1 for a coordinated turn; ArduPlane SITL's plane model gets
    # 0.73-0.75 of it (25 deg at 15.3 m/s turned at 12.5 deg/s, not 17.1).
    turn_efficiency: float = 1.0
    # Roll response: 0 = the bank slews at bank_rate_max straight to its command; > 0 = a second
    # order of this natural frequency (rad/s) and damping, still rate-limited. ArduPlane SITL's
    # step 0 -> 25 deg: 0.1 s dead, 17 deg at 0.3 s, a peak of 30 deg at 0.6 s, settled by 1.2 s
    # (omega 7, zeta 0.45).
    roll_omega: float = 0.0
    roll_zeta: float = 0.45


@dataclass(slots=True)
class ModelState:
    """True state of the aircraft."""

    north: float = 0.0  # m from home
    east: float = 0.0  # m from home
    alt: float = 0.0  # m AMSL
    heading: float = 0.0  # rad, true heading of the airframe, clockwise from north
    bank: float = 0.0  # rad, positive right wing down (turning right)
    bank_rate: float = 0.0  # rad/s (the second-order roll response)
    airspeed: float = 0.0  # m/s
    vz_up: float = 0.0  # m/s, positive up
    on_ground: bool = True


@dataclass(slots=True)
class ModelCommand:
    """What the autopilot asks of the airframe at this instant."""

    airspeed: float = 0.0  # m/s (clamped by the model)
    bank: float = 0.0  # rad (clamped by the model)
    climb_rate: float = 0.0  # m/s, positive up (clamped by the model)
    throttle: bool = False  # False: engine off -> glides down at sink_max once airborne


@dataclass
class FixedWingModel:
    """A kinematic fixed-wing aircraft about a home point.

    ``wind_north``/``wind_east`` are the components of the velocity of the air mass (m/s,
    the direction the wind blows *towards*). ``gps_sigma`` is the standard deviation of the
    horizontal GPS noise in metres (vertical noise is 1.5 times that, as on real receivers).
    """

    home_lat: float
    home_lon: float
    home_alt: float
    params: ModelParams = field(default_factory=ModelParams)
    wind_north: float = 0.0
    wind_east: float = 0.0
    gps_sigma: float = 0.0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    state: ModelState = field(default_factory=ModelState)
    cmd: ModelCommand = field(default_factory=ModelCommand)

    def __post_init__(self) -> None:
        if self.state.alt == 0.0:
            self.state.alt = self.home_alt

    # ------------------------------------------------------------------ dynamics
    def step(self, dt: float) -> None:
        """Advance the true state by ``dt`` seconds under the current command."""
        if dt <= 0.0:
            return
        p, s, c = self.params, self.state, self.cmd
        if s.on_ground:
            self._step_ground(dt)
            return
        # The lockstep simulator steps 5 times per tick and aircraft: the state is worked on in
        # locals, by the very expressions of the model, and written back once.
        v_min, v_max, climb_max, sink_max = p.airspeed_min, p.airspeed_max, p.climb_max, p.sink_max
        throttle = c.throttle
        # Airspeed: first-order towards the clamped command. Exact discretisation so that
        # large steps (the lockstep simulator) stay stable.
        v_cmd = min(max(c.airspeed, v_min), v_max) if throttle else v_min
        a = 1.0 - math.exp(-dt / p.airspeed_tau)
        v = s.airspeed
        v += (v_cmd - v) * a
        v = min(max(v, v_min), v_max)
        # Bank: rate-limited towards the clamped command.
        bank_max = p.bank_max
        b_cmd = min(max(c.bank, -bank_max), bank_max)
        bank = s.bank
        if p.roll_omega > 0.0:
            w = p.roll_omega
            rate = s.bank_rate + (w * w * (b_cmd - bank) - 2.0 * p.roll_zeta * w * s.bank_rate) * dt
            rate = min(max(rate, -p.bank_rate_max), p.bank_rate_max)
            s.bank_rate = rate
            bank += rate * dt
        else:
            db = b_cmd - bank
            max_db = p.bank_rate_max * dt
            bank += min(max(db, -max_db), max_db)
        # Vertical speed: lag then clamp; without throttle the aircraft glides down.
        vz_cmd = min(max(c.climb_rate, -sink_max), climb_max) if throttle else -sink_max
        vz = s.vz_up
        vz += (vz_cmd - vz) * (1.0 - math.exp(-dt / p.climb_tau))
        vz = min(max(vz, -sink_max), climb_max)
        # Coordinated turn: psi_dot = g tan(phi) / V.
        heading = (s.heading + p.turn_efficiency * G * math.tan(bank) / v * dt) % (2.0 * math.pi)
        # Horizontal airspeed is V cos(gamma); ground velocity adds the wind.
        v_h = math.sqrt(max(v**2 - vz**2, 0.0))
        s.north += (v_h * math.cos(heading) + self.wind_north) * dt
        s.east += (v_h * math.sin(heading) + self.wind_east) * dt
        alt = s.alt + vz * dt
        s.airspeed, s.bank, s.vz_up, s.heading, s.alt = v, bank, vz, heading, alt
        if alt <= self.home_alt:  # touched the ground (crash or glide to the ground)
            s.alt = self.home_alt
            s.on_ground = True
            s.airspeed = 0.0
            s.vz_up = 0.0
            s.bank = 0.0

    def _step_ground(self, dt: float) -> None:
        """Ground roll along the heading; lift-off at airspeed_min with throttle and climb."""
        p, s, c = self.params, self.state, self.cmd
        if not c.throttle:
            s.airspeed = max(0.0, s.airspeed - 2.0 * p.takeoff_accel * dt)
        else:
            s.airspeed = min(s.airspeed + p.takeoff_accel * dt, p.airspeed_max)
        s.north += s.airspeed * math.cos(s.heading) * dt
        s.east += s.airspeed * math.sin(s.heading) * dt
        if c.throttle and s.airspeed >= p.airspeed_min and c.climb_rate > 0.0:
            s.on_ground = False

    # ------------------------------------------------------------------ outputs
    @property
    def ground_velocity(self) -> tuple[float, float, float]:
        """(north, east, up) ground velocity in m/s."""
        s = self.state
        if s.on_ground:
            return (s.airspeed * math.cos(s.heading), s.airspeed * math.sin(s.heading), 0.0)
        v_h = math.sqrt(max(s.airspeed**2 - s.vz_up**2, 0.0))
        return (
            v_h * math.cos(s.heading) + self.wind_north,
            v_h * math.sin(s.heading) + self.wind_east,
            s.vz_up,
        )

    @property
    def course(self) -> float:
        """Course over ground (rad, clockwise from north); the heading when not moving."""
        vn, ve, _ = self.ground_velocity
        if math.hypot(vn, ve) < 0.5:
            return self.state.heading
        return math.atan2(ve, vn) % (2.0 * math.pi)

    @property
    def pitch(self) -> float:
        """Flight-path angle used as the pitch attitude (rad)."""
        s = self.state
        if s.airspeed < 1.0:
            return 0.0
        return math.asin(max(-1.0, min(1.0, s.vz_up / s.airspeed)))

    def geodetic(self, north: float | None = None, east: float | None = None,
                 alt: float | None = None) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of a local point; the true position by default."""
        s = self.state
        n = s.north if north is None else north
        e = s.east if east is None else east
        h = s.alt if alt is None else alt
        lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, self.home_lat, self.home_lon, 0.0)
        return float(lat), float(lon), float(h)

    def local(self, lat: float, lon: float) -> tuple[float, float]:
        """(north, east) metres from home of a geodetic point."""
        e, n, _ = pymap3d.geodetic2enu(lat, lon, 0.0, self.home_lat, self.home_lon, 0.0)
        return float(n), float(e)

    def gps_noise(self) -> tuple[float, float, float]:
        """One draw of (north, east, up) GPS error in metres."""
        if self.gps_sigma <= 0.0:
            return (0.0, 0.0, 0.0)
        dn, de, du = self.rng.normal(0.0, self.gps_sigma, 3)
        return (float(dn), float(de), float(du) * 1.5)


def turn_radius(airspeed: float, bank: float) -> float:
    """Radius (m) of a coordinated level turn at ``airspeed`` (m/s) and ``bank`` (rad)."""
    return airspeed**2 / (G * math.tan(bank))


def wind_components(speed: float, direction_from_deg: float) -> tuple[float, float]:
    """(north, east) velocity of the air mass for a wind of ``speed`` m/s blowing *from*
    ``direction_from_deg`` (meteorological convention, as ArduPilot's SIM_WIND_DIR)."""
    d = math.radians(direction_from_deg)
    return (-speed * math.cos(d), -speed * math.sin(d))
