"""The pure fixed-wing model: turn radius, envelope limits, wind, GPS noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.model import (
    PORPOISE_CLIMB,
    FixedWingModel,
    G,
    ModelParams,
    porpoising_params,
    turn_radius,
    wind_components,
)


def airborne(**kw) -> FixedWingModel:
    m = FixedWingModel(43.0, 1.0, 100.0, **kw)
    s = m.state
    s.on_ground, s.alt, s.airspeed = False, 200.0, 20.0
    m.cmd.throttle, m.cmd.airspeed = True, 20.0
    return m


@pytest.mark.parametrize(("v", "bank_deg", "eff"), [(15.0, 20.0, 1.0), (20.0, 30.0, 1.0),
                                                   (28.0, 40.0, 1.0), (15.0, 25.0, None)])
def test_turn_radius_matches_turn_efficiency(v: float, bank_deg: float, eff: float | None) -> None:
    """eff 1: a coordinated turn; None: the default, ArduPlane SITL's 0.715 (25 deg at 15 m/s:
    12.5 deg/s, a 69-70 m radius)."""
    m = airborne() if eff is None else airborne(params=ModelParams(turn_efficiency=eff))
    eff = m.params.turn_efficiency
    m.state.airspeed = m.cmd.airspeed = v
    m.cmd.bank = math.radians(bank_deg)
    for _ in range(500):  # roll in
        m.step(0.02)
    pts = []
    for _ in range(3000):
        m.step(0.02)
        pts.append((m.state.north, m.state.east))
    p = np.array(pts)
    # Least-squares circle fit: x² + y² + a x + b y + c = 0.
    A = np.c_[p, np.ones(len(p))]
    a, b, c = np.linalg.lstsq(A, -(p**2).sum(1), rcond=None)[0]
    r = math.sqrt(a * a / 4 + b * b / 4 - c)
    expected = v**2 / (eff * G * math.tan(math.radians(bank_deg)))
    assert r == pytest.approx(expected, rel=0.01)
    assert turn_radius(v, math.radians(bank_deg), eff) == pytest.approx(expected)
    if bank_deg == 25.0:
        assert r == pytest.approx(69.5, abs=1.5)


def test_bank_limits_and_rate() -> None:
    m = airborne(params=ModelParams(roll_omega=0.0, roll_delay=0.0))  # the legacy slew
    m.cmd.bank = math.radians(80.0)
    m.step(0.1)
    assert math.degrees(m.state.bank) == pytest.approx(9.0, abs=0.01)  # 90 deg/s roll rate
    for _ in range(100):
        m.step(0.1)
    assert math.degrees(m.state.bank) == pytest.approx(45.0)  # ROLL_LIMIT_DEG default


def test_roll_step_as_arduplane() -> None:
    """ArduPlane SITL, forced roll 0 -> 25 deg: 0.1 s dead, 63 % at 0.40 s, 90 % at 0.50 s,
    a 21 % overshoot at 0.7 s, settled to +-2 deg by 1.5 s."""
    m = airborne()
    m.cmd.bank = math.radians(25.0)
    t, trace = 0.0, []
    while t < 3.0:
        m.step(0.02)
        t += 0.02
        trace.append((t, math.degrees(m.state.bank)))
    assert max(b for tt, b in trace if tt <= 0.1) < 0.5
    t63 = next(tt for tt, b in trace if b >= 0.632 * 25.0)
    t90 = next(tt for tt, b in trace if b >= 0.9 * 25.0)
    peak_t, peak = max(trace, key=lambda x: x[1])
    assert 0.33 <= t63 <= 0.45 and 0.43 <= t90 <= 0.56
    assert 28.5 <= peak <= 31.0 and 0.55 <= peak_t <= 0.8
    assert all(abs(b - 25.0) < 2.0 for tt, b in trace if tt >= 1.5)


def test_airspeed_as_tecs() -> None:
    """ArduPlane SITL (default TECS), GUIDED_CHANGE_SPEED in level flight: 15 -> 18 reaches 63 %
    in 1.4 s, 90 % in 2.1 s, 0.54 above; 18 -> 13: 63 % in 6.2 s, 90 % in 10.3 s."""
    m = airborne()
    m.state.airspeed = m.cmd.airspeed = 15.0
    for v0, v1, t63_range, t90_range, over_max in ((15.0, 18.0, (1.1, 1.7), (1.7, 2.6), 0.8),
                                                   (18.0, 13.0, (5.0, 7.0), (8.5, 11.0), 0.5)):
        m.cmd.airspeed = v1
        t, trace = 0.0, []
        while t < 20.0:
            m.step(0.02)
            t += 0.02
            trace.append((t, (m.state.airspeed - v0) / (v1 - v0)))
        t63 = next(tt for tt, f in trace if f >= 0.632)
        t90 = next(tt for tt, f in trace if f >= 0.9)
        over = (max(f for _, f in trace) - 1.0) * abs(v1 - v0)
        assert t63_range[0] <= t63 <= t63_range[1] and t90_range[0] <= t90 <= t90_range[1]
        assert 0.0 < over <= over_max
        assert m.state.airspeed == pytest.approx(v1, abs=0.05)


def test_speed_steps_cost_height() -> None:
    """Energy exchange: ArduPlane's altitude moved 3-4 m in those steps; without an altitude
    loop the model's drop is V·dV/g (about (18² - 15²)/2g = 5 m for 15 -> 18)."""
    m = airborne()
    m.state.airspeed = m.cmd.airspeed = 15.0
    h0 = m.state.alt
    m.cmd.airspeed = 18.0
    for _ in range(1000):
        m.step(0.02)
    assert h0 - m.state.alt == pytest.approx((18.0**2 - 15.0**2) / (2 * G), rel=0.1)


def test_airspeed_first_order_and_limits() -> None:
    m = airborne(params=ModelParams(airspeed_omega=0.0))  # the legacy first-order lag
    m.state.airspeed = 22.0
    m.cmd.airspeed = 28.0
    for _ in range(500):  # 10 s
        m.step(0.02)
    assert 27.0 <= m.state.airspeed <= 28.0  # 22 -> 28 m/s in ~10 s, as ArduPlane
    m.cmd.airspeed = 100.0
    for _ in range(2000):
        m.step(0.02)
    assert m.state.airspeed == pytest.approx(30.0, abs=1e-3)
    m.cmd.airspeed = 0.0  # cannot stall below airspeed_min
    for _ in range(2000):
        m.step(0.02)
    assert m.state.airspeed == pytest.approx(10.0, abs=1e-3)


def test_climb_and_sink_limits() -> None:
    m = airborne()
    m.cmd.climb_rate = 50.0
    for _ in range(500):
        m.step(0.02)
    assert m.state.vz_up == pytest.approx(5.0, abs=0.01)  # ArduPlane's TECS_CLMB_MAX default
    m.cmd.climb_rate = -50.0
    for _ in range(500):
        m.step(0.02)
    assert m.state.vz_up == pytest.approx(-5.0, abs=0.01)


def test_wind_adds_to_ground_speed() -> None:
    wn, we = wind_components(5.0, 180.0)  # from the south: blows north
    assert (wn, we) == pytest.approx((5.0, 0.0), abs=1e-9)
    m = airborne(wind_north=wn, wind_east=we)
    m.state.heading = 0.0
    n0 = m.state.north
    for _ in range(500):
        m.step(0.02)
    assert (m.state.north - n0) / 10.0 == pytest.approx(25.0, rel=1e-3)
    m.state.heading = math.pi / 2  # crosswind: course drifts north of east
    vn, ve, _ = m.ground_velocity
    assert (vn, ve) == pytest.approx((5.0, 20.0), abs=1e-6)
    assert math.degrees(m.course) == pytest.approx(math.degrees(math.atan2(20, 5)))


def test_gps_noise_seeded_and_sized() -> None:
    a = airborne(gps_sigma=1.5, rng=np.random.default_rng(7))
    b = airborne(gps_sigma=1.5, rng=np.random.default_rng(7))
    da = np.array([a.gps_noise() for _ in range(4000)])
    db = np.array([b.gps_noise() for _ in range(4000)])
    assert np.array_equal(da, db)
    assert da[:, 0].std() == pytest.approx(1.5, rel=0.05)
    assert airborne().gps_noise() == (0.0, 0.0, 0.0)


def test_geodetic_round_trip() -> None:
    m = airborne()
    lat, lon, _ = m.geodetic(1000.0, -500.0)
    n, e = m.local(lat, lon)
    assert (n, e) == pytest.approx((1000.0, -500.0), abs=1e-3)
    assert lat > 43.0 and lon < 1.0


def _fly_porpoise(params: ModelParams, jitter: float, bank_deg: float = 0.0, seconds: float = 60.0,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """15 m/s, the speed demand re-set every 0.1 s tick as the formation law sets it: about the
    airspeed, ± ``jitter`` against it (0: the demand follows the airspeed, as on the circles of
    phases 1-2). Returns the vertical speed, airspeed and heading rate (rad/s) sampled at 50 Hz
    after the first 20 s."""
    m = airborne(params=params, swing_seed=1)
    m.state.airspeed = m.cmd.airspeed = 15.0
    m.cmd.bank = math.radians(bank_deg)
    vz, v, rate = [], [], []
    for k in range(int(seconds / 0.02)):
        if k % 5 == 0:
            sign = 1.0 if (k // 5) % 2 else -1.0
            m.cmd.airspeed = (15.0 + sign * jitter) if jitter else m.state.airspeed
        h0 = m.state.heading
        m.step(0.02)
        if k * 0.02 >= 20.0:
            vz.append(m.state.vz_true)
            v.append(m.state.airspeed)
            rate.append(((m.state.heading - h0 + math.pi) % (2 * math.pi) - math.pi) / 0.02)
    return np.array(vz), np.array(v), np.array(rate)


def test_porpoising_as_arduplane() -> None:
    """ArduPlane SITL at 15 m/s under the formation law's speed demands (phase 4 of
    examples/paper.toml, /tmp/ap/H1's dataflash logs): a 0.77-0.89 Hz pitch cycle, vertical speed
    2.1-2.4 m/s rms, airspeed ±0.6 m/s rms; in a 25 deg bank the load factor's swing swings the
    turn rate by ±20-25 deg/s. The default (calm) airframe has none of it."""
    vz, v, _ = _fly_porpoise(porpoising_params(), jitter=1.0)
    assert float(np.std(vz)) == pytest.approx(2.26, abs=0.25)
    assert 0.45 < float(np.std(v)) < 0.95
    ups = np.count_nonzero((vz[:-1] < 0.0) & (vz[1:] >= 0.0))  # upward zero crossings in 40 s
    assert 0.7 < ups / 40.0 < 1.0  # Hz
    _, _, rate = _fly_porpoise(porpoising_params(), jitter=1.0, bank_deg=25.0)
    assert math.degrees(float(np.std(rate))) > 10.0
    assert math.degrees(float(np.mean(rate))) == pytest.approx(12.5, abs=1.5)  # the mean turn is kept
    vz, v, rate = _fly_porpoise(ModelParams(), jitter=1.0, bank_deg=25.0)
    assert float(np.std(vz)) < 0.1
    assert math.degrees(float(np.std(rate))) < 0.5


def test_no_porpoising_while_the_demand_follows_the_airspeed() -> None:
    """ArduPlane's circles of phases 1-2 (the demand about the airspeed): vertical speed
    0.1-0.4 m/s rms. A demand that follows the airspeed never starts the cycle."""
    vz, _, _ = _fly_porpoise(porpoising_params(), jitter=0.0, bank_deg=25.0)
    assert float(np.std(vz)) < 0.05


def test_porpoising_is_seeded() -> None:
    """The swing's draws are its own: the same seed flies the same swing (lockstep runs repeat)."""
    a = _fly_porpoise(porpoising_params(), jitter=1.0, seconds=30.0)[0]
    b = _fly_porpoise(porpoising_params(), jitter=1.0, seconds=30.0)[0]
    assert np.array_equal(a, b)


def _swing_under(demands: list[float], dt: float, offset: float = 0.0, latency: float | None = None,
                 swinging: bool = False) -> float:
    """Mean swing amplitude (m/s) over the last 20 s of a level flight at 15 m/s handed a new speed
    demand every 0.1 s from ``offset`` s on, stepped at ``dt``: ``demands[k]``, or with ``latency``
    the airspeed flown that long before (a law following the airspeed through a late link).
    ``swinging`` starts it in the full swing."""
    m = airborne(params=porpoising_params(), swing_seed=1)
    m.state.airspeed = m.cmd.airspeed = 15.0
    if swinging:
        m.state.swing_amp = PORPOISE_CLIMB
        m.state.swing_drive = 0.3**2 * m.params.porpoise_tau / m.params.porpoise_tick
    past: list[tuple[float, float]] = [(0.0, 15.0)]
    n = round(len(demands) * 0.1 / dt)
    amps = []
    for i in range(n):
        t = i * dt
        k = math.floor((t - offset) / 0.1 + 1e-9)  # the demands that have arrived by t
        if 0 <= k < len(demands):
            if latency is None:
                m.cmd.airspeed = demands[k]
            else:
                seen = [v for tv, v in past if tv <= offset + k * 0.1 - latency + 1e-9]
                v_seen = seen[-1] if seen else 15.0
                if abs(v_seen - m.cmd.airspeed) > 0.2:  # the CommandBudget's deadband
                    m.cmd.airspeed = v_seen
        m.step(dt)
        past.append((t + dt, m.state.airspeed))
        if t >= len(demands) * 0.1 - 20.0:
            amps.append(m.state.swing_amp)
    return float(np.mean(amps))


def test_swing_is_independent_of_the_step_and_of_the_demands_arrival() -> None:
    """The same speed demands (the formation law's tick-to-tick jitter, 0.3 m/s rms) give the same
    swing whether the model is stepped at 0.1 s (the lockstep tick), 0.01 s, or at uneven steps
    with the demands arriving between the lockstep's steps (the MAVLink stub's real processes)."""
    rng = np.random.default_rng(3)
    demands = list(15.0 + 0.3 * rng.standard_normal(600))
    ref = _swing_under(demands, 0.1)
    assert ref == pytest.approx(PORPOISE_CLIMB, rel=0.2)
    assert _swing_under(demands, 0.01) == pytest.approx(ref, rel=0.1)
    assert _swing_under(demands, 0.01, offset=0.05) == pytest.approx(ref, rel=0.1)
    assert _swing_under(demands, 0.025, offset=0.0375) == pytest.approx(ref, rel=0.1)


@pytest.mark.parametrize("latency", [0.0, 0.1, 0.15])
def test_a_demand_following_the_airspeed_late_does_not_feed_the_swing(latency: float) -> None:
    """A demand that repeats the airspeed the law was told (the circles of phases 1-2), however late
    it arrives (the real processes at 10x: 0.05-0.15 s of simulated time), lets a swing die out:
    measured against the airspeed at its arrival it jumped by latency·dV/dt, and the demo's swing
    fed itself on its circles."""
    assert _swing_under([15.0] * 600, 0.02, latency=latency, swinging=True) < 0.3
