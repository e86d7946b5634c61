"""Pure kinematic fixed-wing model: no IO, no clock, time is passed in as ``dt``.

State is kept in a local flat frame about the home point (north/east metres, altitude
AMSL metres); conversion to geodetic coordinates is done with :mod:`pymap3d` by
:meth:`FixedWingModel.geodetic`. The model is deliberately simple but exposes the
control problems a real fixed-wing has:

* airspeed follows its command as ArduPlane's TECS does (a second order whose acceleration
  is bounded, faster up with the throttle than down with the drag; the legacy first-order lag
  when ``airspeed_omega`` is 0) and is clamped to ``[airspeed_min, airspeed_max]`` (it cannot
  hover, it cannot be made arbitrarily fast); speeding up costs altitude and slowing down
  gives some back (``energy_exchange``);
* the bank angle follows its command after a dead time, as a rate-limited second order, and
  is clamped to ``bank_max``; the turn rate is ``turn_efficiency·g·tan(bank)/V`` (ArduPlane
  SITL's plane model gets 0.72 of a coordinated turn, so its radius is
  ``V²/(0.72·g·tan bank)``);
* the climb rate follows its command with a short lag and is clamped to
  ``[-sink_max, climb_max]``;
* optionally (:func:`porpoising_params`), under a speed demand that moves against the airspeed at
  every tick (the formation law's), the pitch porpoises as ArduPlane's TECS does: a seeded 0.8 Hz
  swing of the vertical speed, the height and the airspeed, whose load factor swings the turn
  rate in a bank (``porpoise_*``);
* the ground velocity is the air velocity plus a constant wind;
* GPS fixes carry white Gaussian noise drawn from a seeded :class:`numpy.random.Generator`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pymap3d

from onboard.mission import G  # standard gravity: one value for the aircraft and the law


@dataclass(slots=True)
class ModelParams:
    """Envelope and response times of the airframe (SI units, angles in radians)."""

    airspeed_min: float = 10.0  # m/s; below this the wing stalls, so the model never goes under
    airspeed_max: float = 30.0  # m/s
    airspeed_tau: float = 3.0  # s; the first-order lag used when airspeed_omega is 0
    # TECS-like airspeed response: a second order of this natural frequency (rad/s) and damping
    # whose acceleration is bounded by accel_max (throttle) and decel_max (drag). ArduPlane SITL
    # (plane.parm, default TECS), GUIDED_CHANGE_SPEED 15 -> 18: 63 % in 1.4 s, a peak 0.5 above;
    # 18 -> 13: 63 % in 6.2 s, 90 % in 10.3 s (about 0.5 m/s² of deceleration), 0.4 below.
    airspeed_omega: float = 1.1
    airspeed_zeta: float = 0.5
    accel_max: float = 2.0  # m/s² (twice that in the full-throttle take-off climb: 3.5-4 seen)
    # m/s² at drag_ref_speed, as the drag with V²: ArduPlane slowed 18 -> 13 at 0.5 m/s², and
    # 27.5 -> 22.5 after its take-off at 1.2-1.3 m/s².
    decel_max: float = 0.5
    drag_ref_speed: float = 16.0  # m/s
    # Vertical speed lost per unit of V·dV/dt / g: the pitch trades height for speed before the
    # throttle catches up (ArduPlane lost 2-4 m in those speed steps), and gives back height when
    # slowing down unless a descent (over 1 m/s) is asked: then TECS spends the excess, as after
    # ArduPlane's take-off overshoot. 0 = none.
    energy_exchange: float = 1.0
    bank_max: float = math.radians(45.0)  # ArduPlane ROLL_LIMIT_DEG default
    bank_rate_max: float = math.radians(90.0)  # rad/s; ArduPlane RLL2SRV_RMAX (75 deg/s seen)
    climb_max: float = 5.0  # m/s; ArduPlane TECS_CLMB_MAX default
    sink_max: float = 5.0  # m/s; ArduPlane TECS_SINK_MAX default
    climb_tau: float = 1.0  # s, lag of the vertical speed on its command
    takeoff_accel: float = 7.5  # m/s², ground roll (ArduPlane SITL: 0.6 -> 16 m/s in 2 s)
    rotate_speed: float = 16.0  # m/s, lift-off (never below airspeed_min)
    takeoff_climb: float = 9.5  # m/s, full-throttle climb of TAKEOFF (ArduPlane: 9.3-9.8)
    # Turn rate per g·tan(bank)/V: 1 for a coordinated turn; ArduPlane SITL's plane model gets
    # 0.713-0.718 of it (forced rolls of 20/25/30 deg at 15 m/s: 9.7/12.5/15.5 deg/s).
    turn_efficiency: float = 0.715
    # Roll response: 0 = the bank slews at bank_rate_max straight to its command; > 0 = a second
    # order of this natural frequency (rad/s) and damping, still rate-limited, after roll_delay s.
    # ArduPlane SITL's step 0 -> 25 deg: 0.1 s dead, 63 % at 0.38 s, a peak of 30 deg at 0.7 s,
    # 23 deg at 1.3 s.
    roll_omega: float = 5.5
    roll_zeta: float = 0.45
    roll_delay: float = 0.1  # s
    # Sideslip: the velocity swings off the nose as the aircraft rolls, adverse (a roll to the
    # right slips it left), beta' = (-sideslip_gain·p - beta) / sideslip_tau with p the roll rate.
    # ArduPlane SITL in a 1.4 s roll oscillation of 5.3 deg: its ground velocity swung 1.3 m/s
    # sideways, 0.45 s behind the roll, six times what the bank alone gives at that frequency:
    # SLIP_GAIN (slipping_params) reproduces that. Off (0) by default: the stub's own course hold
    # (GUIDED_CHANGE_HEADING) is not tuned for it yet.
    sideslip_gain: float = 0.0  # s
    sideslip_tau: float = 0.12  # s
    # Porpoising: ArduPlane SITL's TECS/pitch loop at 15 m/s, fed a speed demand that changes at
    # every 10 Hz tick (the formation law's), falls into a limit cycle at 0.77-0.89 Hz: pitch
    # ±13 deg, vertical speed ±3.2 m/s, airspeed ±0.9 m/s, height ±0.8 m. In a bank that swing of
    # the load factor (±1.6 g) swings the turn rate by ±20-25 deg/s, each aircraft at its own
    # phase: the heading offsets it leaves at every turn are what loosens ArduPlane's formation
    # (phase-4 p95 1.8-2.4 m). A smooth demand (the circles of phases 1-2) leaves it at ±1-2 deg.
    # Modelled by its envelope, driven as TECS is: by how the speed error it is handed moves
    # from one demand to the next. The formation law's velocity feedback asks against the airspeed
    # and moves that error at every tick (its airspeed demand jumped by 0.29-0.35 m/s rms per tick
    # in ArduPlane's phases 3-4); a demand that follows the airspeed (the circles of phases 1-2,
    # 0.04-0.14) hands TECS the same, small error each time, and a speed step one jump (no cycle
    # seen in ArduPlane's speed steps). Each jump counts at most porpoise_step; the rms per
    # porpoise_tick over porpoise_tau takes the amplitude from 0 at porpoise_quiet to
    # porpoise_climb at porpoise_loud (fitted on the mission's phase-4 vertical speed, 2.2 m/s rms
    # as ArduPlane's). Off (0) in ModelParams() (porpoising_params has it): the lockstep tests and
    # the fault matrix are judged on the calm airframe.
    porpoise_climb: float = 0.0  # m/s, amplitude of the vertical speed swing (PORPOISE_CLIMB)
    porpoise_hz: float = 0.83  # Hz, the mean of the cycle's frequency
    porpoise_hz_spread: float = 0.06  # Hz: each aircraft's frequency within ± this of the mean
    porpoise_walk: float = 0.5  # rad/sqrt(s), random walk of the phase (the cycle is no clock)
    porpoise_speed: float = 2.0  # airspeed swing per the height swing's g·h/V (throttle adds to pitch)
    porpoise_quiet: float = 0.1  # m/s, rms jump of the speed error per tick: no swing below
    porpoise_loud: float = 0.18  # m/s rms per tick: the full swing above
    porpoise_step: float = 0.5  # m/s: the most one jump counts
    porpoise_tick: float = 0.1  # s: the demand's nominal update period (the daemon's 10 Hz)
    porpoise_tau: float = 4.0  # s, the activity's and the envelope's time constant
    # s: a demand that repeats the airspeed flown up to this long ago is no news to TECS. The law
    # computes its demand from the airspeed it was last told, which reaches the autopilot late: by
    # 10-20 ms on ArduPlane at 1x, by 0.05-0.15 s of simulated time on the stub's real processes at
    # 10x. Measured against the airspeed of the arrival instant, a demand following the swing that
    # late jumped by L·dV/dt (0.6-0.8 m/s at 4 demands/s): the swing fed itself on the demo's
    # circles of phases 1-2, calm on ArduPlane and in lockstep (no latency).
    porpoise_latency: float = 0.1


_LAGS = 10  # the latencies tried for a demand (FixedWingModel._swing): porpoise_latency in 10ths
SLIP_GAIN = 0.21  # s: ArduPlane SITL's sideslip per roll rate (ModelParams.sideslip_gain)
PORPOISE_CLIMB = 3.2  # m/s: ArduPlane SITL's vertical speed swing (ModelParams.porpoise_climb)


def slipping_params() -> ModelParams:
    """The fitted airframe with ArduPlane SITL's sideslip in rolls (docs/design.md): the one on
    which the laws' velocity feedback rings unless autopilot.velocity_filter_s is set."""
    return ModelParams(sideslip_gain=SLIP_GAIN)


def porpoising_params() -> ModelParams:
    """The fitted airframe with ArduPlane SITL's TECS porpoising under the formation law's speed
    demands (docs/design.md), the command lines' default: on examples/paper.toml, seeds 0-7, its
    phases last as long as ArduPlane's (within 15 % on average) and its formation is as loose
    (phase-4 p95 mean 1.98 m against ArduPlane's 2.05; 0.2 without the swing)."""
    return ModelParams(porpoise_climb=PORPOISE_CLIMB)


def ideal_params() -> ModelParams:
    """The ideal airframe the stub was before it was fitted to ArduPlane: a coordinated turn,
    the bank slewing straight to its command, a first-order airspeed with no height traded.
    For tests of the laws themselves (the wind handling), apart from ArduPlane's limits."""
    return ModelParams(turn_efficiency=1.0, roll_omega=0.0, roll_delay=0.0, airspeed_omega=0.0,
                       energy_exchange=0.0, porpoise_climb=0.0)


#: The stub's airframes by name (``vl-sitl sim|vehicles|demo --airframe``). ``arduplane``, what
#: the command lines fly by default, is the one that behaves as ArduPlane SITL does under the
#: formation: fitted to it, with its TECS porpoising (porpoising_params). ``calm`` is the same
#: without the porpoising (ModelParams(), what the library's Simulation and Swarm fly unless
#: told): the lockstep tests judge the laws and the fault matrix on it, where a seeded swing
#: would blur the bounds they measure. ``slip`` is the calm one with ArduPlane's sideslip in
#: rolls; ``ideal`` the coordinated airframe the stub was before it was fitted.
AIRFRAMES: dict[str, Callable[[], ModelParams]] = {
    "arduplane": porpoising_params, "calm": ModelParams, "slip": slipping_params, "ideal": ideal_params,
}
DEFAULT_AIRFRAME = "arduplane"
AIRFRAME_HELP = ("the stub fitted to ArduPlane SITL, with its TECS porpoising under the formation's speed "
                 "demands (arduplane, the default: a formation as loose as ArduPlane's), the same without the "
                 "porpoising (calm), the calm one with ArduPlane's sideslip in rolls (slip), or the ideal "
                 "coordinated airframe")


@dataclass(slots=True)
class ModelState:
    """True state of the aircraft."""

    north: float = 0.0  # m from home
    east: float = 0.0  # m from home
    alt: float = 0.0  # m AMSL
    heading: float = 0.0  # rad, true heading of the airframe, clockwise from north
    bank: float = 0.0  # rad, positive right wing down (turning right)
    bank_rate: float = 0.0  # rad/s (the second-order roll response)
    beta: float = 0.0  # rad, sideslip: the air velocity's direction is heading + beta
    accel: float = 0.0  # m/s², rate of change of the airspeed (the second-order response)
    airspeed: float = 0.0  # m/s
    vz_up: float = 0.0  # m/s, positive up: the climb the altitude loop is flying
    vz_true: float = 0.0  # m/s, the actual vertical speed: vz_up less the energy exchange
    # The porpoising swing (ModelParams.porpoise_*): its amplitude (m/s of vertical speed), phase
    # (rad), the jumps of the speed error driving it (m²/s², squared and summed, decaying), its
    # share of `airspeed` (m/s).
    swing_amp: float = 0.0
    swing_phase: float = 0.0
    swing_drive: float = 0.0
    swing_v: float = 0.0
    on_ground: bool = True


@dataclass(slots=True)
class ModelCommand:
    """What the autopilot asks of the airframe at this instant."""

    airspeed: float = 0.0  # m/s (clamped by the model)
    bank: float = 0.0  # rad (clamped by the model)
    climb_rate: float = 0.0  # m/s, positive up (clamped by the model)
    throttle: bool = False  # False: engine off -> glides down at sink_max once airborne
    takeoff: bool = False  # full-throttle take-off climb: up to takeoff_climb, not climb_max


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
    swing_seed: int = 0  # seeds the porpoising swing's frequency and phase (not the GPS noise's draws)
    state: ModelState = field(default_factory=ModelState)
    cmd: ModelCommand = field(default_factory=ModelCommand)

    def __post_init__(self) -> None:
        if self.state.alt == 0.0:
            self.state.alt = self.home_alt
        self._t = 0.0  # s of model time: the clock of the roll dead time
        self._bank_queue: deque[tuple[float, float]] = deque()  # (time, bank command)
        self._bank_out = 0.0
        # Each aircraft's own cycle: ArduPlane's three ran at 0.77, 0.82 and 0.86 Hz.
        self._swing_rng = np.random.default_rng([0x5EED, self.swing_seed])
        spread = self.params.porpoise_hz_spread
        self._swing_hz = self.params.porpoise_hz + float(self._swing_rng.uniform(-spread, spread))
        self.state.swing_phase = float(self._swing_rng.uniform(0.0, 2.0 * math.pi))
        self._last_demand: float | None = None  # the airspeed demand last seen
        # The airspeed flown over the last porpoise_latency s, (model time, m/s), and at the last
        # demand the airspeeds porpoise_latency·k/_LAGS ago, k = 0.._LAGS.
        self._swing_t = 0.0
        self._v_hist: deque[tuple[float, float]] = deque()
        self._last_v_lagged: list[float] = []

    def _delayed_bank(self, b_cmd: float, dt: float) -> float:
        """The bank command given ``roll_delay`` seconds ago."""
        self._t = t = self._t + dt
        q = self._bank_queue
        q.append((t, b_cmd))
        horizon = t - self.params.roll_delay + 1e-9
        while q and q[0][0] <= horizon:
            self._bank_out = q.popleft()[1]
        return self._bank_out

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
        v_cmd = min(max(c.airspeed, v_min), v_max) if throttle else v_min
        v = s.airspeed - s.swing_v  # the speed TECS holds: the porpoising swing rides on it
        if p.airspeed_omega > 0.0:
            # TECS-like: second order, acceleration bounded (semi-implicit Euler: stable for
            # the lockstep simulator's 0.02 s steps).
            w = p.airspeed_omega
            acc = s.accel + (w * w * (v_cmd - v) - 2.0 * p.airspeed_zeta * w * s.accel) * dt
            up = p.accel_max * (2.0 if c.takeoff else 1.0)
            down = p.decel_max * (v / p.drag_ref_speed) ** 2
            acc = min(max(acc, -down), up)
            v_new = min(max(v + acc * dt, v_min), v_max)
            acc = (v_new - v) / dt
        else:
            # First order towards the clamped command, exact discretisation.
            v_new = v + (v_cmd - v) * (1.0 - math.exp(-dt / p.airspeed_tau))
            v_new = min(max(v_new, v_min), v_max)
            acc = 0.0
        s.accel = acc
        v = v_new
        # Bank: the command after the dead time, rate-limited towards it.
        bank_max = p.bank_max
        b_cmd = min(max(c.bank, -bank_max), bank_max)
        if p.roll_delay > 0.0:
            b_cmd = self._delayed_bank(b_cmd, dt)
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
        if c.takeoff:
            climb_max = max(climb_max, p.takeoff_climb)
        vz_cmd = min(max(c.climb_rate, -sink_max), climb_max) if throttle else -sink_max
        vz = s.vz_up
        vz += (vz_cmd - vz) * (1.0 - math.exp(-dt / p.climb_tau))
        vz = min(max(vz, -sink_max), climb_max)
        # Energy exchange: the height the pitch gives away to speed up (and takes back).
        # Not in the full-throttle take-off climb: there the thrust pays for both.
        exchange = 0.0 if c.takeoff else p.energy_exchange * v * acc / G
        if exchange < 0.0 and vz_cmd < -1.0:
            exchange = 0.0
        vz_h = vz - exchange
        # The porpoising swing: its vertical speed adds to the climb, its vertical acceleration to
        # the lift (so to the turn rate in a bank), the height it trades to the airspeed.
        load = G
        v_true = v
        if p.porpoise_climb > 0.0:
            w_swing, a_swing, v_swing = self._swing(c, dt)
            vz_h += w_swing
            load += a_swing
            v_true = max(v + v_swing, 1.0)
            s.swing_v = v_true - v
        # Turn: psi_dot = eff n g tan(phi) / V (eff = 1: coordinated; n = 1 but in the swing).
        heading = (s.heading + p.turn_efficiency * load * math.tan(bank) / v_true * dt) % (2.0 * math.pi)
        beta = s.beta
        if p.sideslip_gain > 0.0:
            roll_rate = (bank - s.bank) / dt
            beta += (-p.sideslip_gain * roll_rate - beta) * (1.0 - math.exp(-dt / p.sideslip_tau))
            s.beta = beta
        # Horizontal airspeed is V cos(gamma), along heading + beta; ground velocity adds the wind.
        v_h = math.sqrt(max(v_true**2 - vz_h**2, 0.0))
        s.north += (v_h * math.cos(heading + beta) + self.wind_north) * dt
        s.east += (v_h * math.sin(heading + beta) + self.wind_east) * dt
        alt = s.alt + vz_h * dt
        s.airspeed, s.bank, s.vz_up, s.heading, s.alt = v_true, bank, vz, heading, alt
        s.vz_true = vz_h
        if alt <= self.home_alt:  # touched the ground (crash or glide to the ground)
            s.alt = self.home_alt
            s.on_ground = True
            s.airspeed = 0.0
            s.vz_up = s.vz_true = s.accel = s.bank_rate = s.beta = 0.0
            s.bank = s.swing_amp = s.swing_drive = s.swing_v = 0.0

    def _swing(self, c: ModelCommand, dt: float) -> tuple[float, float, float]:
        """Advance the porpoising swing: (vertical speed m/s, vertical acceleration m/s², airspeed
        m/s) it adds now. Its envelope follows the speed demand's activity; the full-throttle
        take-off climb, or the engine off, is no TECS speed loop and lets it die out."""
        p, s = self.params, self.state
        decay = math.exp(-dt / p.porpoise_tau)
        s.swing_drive *= decay
        # The airspeed's history (the swing included), sampled at the step's start as the demand is.
        self._swing_t = t = self._swing_t + dt
        hist = self._v_hist
        hist.append((t, s.airspeed))
        while len(hist) > 2 and hist[1][0] <= t - p.porpoise_latency:
            hist.popleft()
        if c.airspeed != self._last_demand:  # a new demand: the move of the speed error it hands TECS
            v_lagged = [self._airspeed_at(t - p.porpoise_latency * k / _LAGS) for k in range(_LAGS + 1)]
            if self._last_demand is not None and self._last_v_lagged:
                # The change of the demand less that of the airspeed it may have been computed from,
                # the lag (0..porpoise_latency) that explains most of it: with no lag this is the
                # speed error's jump, demand - airspeed at each arrival.
                d_dem = c.airspeed - self._last_demand
                jump = min((d_dem - (a - b) for a, b in zip(v_lagged, self._last_v_lagged, strict=True)),
                           key=abs)
                jump = min(max(jump, -p.porpoise_step), p.porpoise_step)
                s.swing_drive += jump * jump
            self._last_demand, self._last_v_lagged = c.airspeed, v_lagged
        target = 0.0
        if c.throttle and not c.takeoff:
            # The rms jump per tick: a steady jitter of x per tick holds drive at x²·tau/tick.
            x = math.sqrt(s.swing_drive * p.porpoise_tick / p.porpoise_tau)
            span = max(p.porpoise_loud - p.porpoise_quiet, 1e-6)
            target = p.porpoise_climb * min(max((x - p.porpoise_quiet) / span, 0.0), 1.0)
        s.swing_amp = target + (s.swing_amp - target) * decay
        omega = 2.0 * math.pi * self._swing_hz
        s.swing_phase = (s.swing_phase + omega * dt
                         + p.porpoise_walk * math.sqrt(dt) * float(self._swing_rng.normal())) % (2.0 * math.pi)
        amp, ph = s.swing_amp, s.swing_phase
        # Height swing -amp/omega·cos(ph), paid (porpoise_speed times over) by the airspeed.
        v_ref = max(s.airspeed - s.swing_v, 1.0)
        v_swing = p.porpoise_speed * G * amp * math.cos(ph) / (omega * v_ref)
        return amp * math.sin(ph), amp * omega * math.cos(ph), v_swing

    def _airspeed_at(self, t: float) -> float:
        """The airspeed at model time ``t`` (the swing included), linear between the steps' samples:
        the same whatever the step size."""
        hist = self._v_hist
        t0, v0 = hist[0]
        if t <= t0:
            return v0
        for t1, v1 in hist:
            if t1 >= t:
                return v0 + (v1 - v0) * (t - t0) / (t1 - t0) if t1 > t0 else v1
            t0, v0 = t1, v1
        return v0

    def _step_ground(self, dt: float) -> None:
        """Ground roll along the heading; lift-off at airspeed_min with throttle and climb."""
        p, s, c = self.params, self.state, self.cmd
        if not c.throttle:
            s.airspeed = max(0.0, s.airspeed - 2.0 * p.takeoff_accel * dt)
        else:
            s.airspeed = min(s.airspeed + p.takeoff_accel * dt, p.airspeed_max)
        s.north += s.airspeed * math.cos(s.heading) * dt
        s.east += s.airspeed * math.sin(s.heading) * dt
        if c.throttle and s.airspeed >= max(p.rotate_speed, p.airspeed_min) and c.climb_rate > 0.0:
            s.on_ground = False

    # ------------------------------------------------------------------ outputs
    @property
    def ground_velocity(self) -> tuple[float, float, float]:
        """(north, east, up) ground velocity in m/s."""
        s = self.state
        if s.on_ground:
            return (s.airspeed * math.cos(s.heading), s.airspeed * math.sin(s.heading), 0.0)
        v_h = math.sqrt(max(s.airspeed**2 - s.vz_true**2, 0.0))
        track = s.heading + s.beta
        return (
            v_h * math.cos(track) + self.wind_north,
            v_h * math.sin(track) + self.wind_east,
            s.vz_true,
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
        return math.asin(max(-1.0, min(1.0, s.vz_true / s.airspeed)))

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


def turn_radius(airspeed: float, bank: float, efficiency: float = 1.0) -> float:
    """Radius (m) of a level turn at ``airspeed`` (m/s) and ``bank`` (rad); ``efficiency`` is
    the turn rate per g·tan(bank)/V (1: coordinated, ModelParams.turn_efficiency)."""
    return airspeed**2 / (efficiency * G * math.tan(bank))


def wind_components(speed: float, direction_from_deg: float) -> tuple[float, float]:
    """(north, east) velocity of the air mass for a wind of ``speed`` m/s blowing *from*
    ``direction_from_deg`` (meteorological convention, as ArduPilot's SIM_WIND_DIR)."""
    d = math.radians(direction_from_deg)
    return (-speed * math.cos(d), -speed * math.sin(d))
