"""The pure fixed-wing model: turn radius, envelope limits, wind, GPS noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.model import FixedWingModel, G, turn_radius, wind_components


def airborne(**kw) -> FixedWingModel:
    m = FixedWingModel(43.0, 1.0, 100.0, **kw)
    s = m.state
    s.on_ground, s.alt, s.airspeed = False, 200.0, 20.0
    m.cmd.throttle, m.cmd.airspeed = True, 20.0
    return m


@pytest.mark.parametrize(("v", "bank_deg"), [(15.0, 20.0), (20.0, 30.0), (28.0, 40.0)])
def test_turn_radius_matches_coordinated_turn(v: float, bank_deg: float) -> None:
    m = airborne()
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
    expected = v**2 / (G * math.tan(math.radians(bank_deg)))
    assert r == pytest.approx(expected, rel=0.01)
    assert turn_radius(v, math.radians(bank_deg)) == pytest.approx(expected)


def test_bank_limits_and_rate() -> None:
    m = airborne()
    m.cmd.bank = math.radians(80.0)
    m.step(0.1)
    assert math.degrees(m.state.bank) == pytest.approx(6.0, abs=0.01)  # 60 deg/s roll rate
    for _ in range(100):
        m.step(0.1)
    assert math.degrees(m.state.bank) == pytest.approx(45.0)  # ROLL_LIMIT_DEG default


def test_airspeed_first_order_and_limits() -> None:
    m = airborne()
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
    assert m.state.vz_up == pytest.approx(4.0, abs=0.01)
    m.cmd.climb_rate = -50.0
    for _ in range(500):
        m.step(0.02)
    assert m.state.vz_up == pytest.approx(-4.0, abs=0.01)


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
