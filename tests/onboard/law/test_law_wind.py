"""The wind as the core sees it: the estimator, the speed window, and the air-relative command."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.agent.interface import guided_command
from onboard.law.commands import acceleration_to_command
from onboard.law.wind import WindEstimator, air_velocity, ground_speed, speed_window, wind_from_meteo
from onboard.mission import AutopilotSettings, Envelope, MissionError, loads
from sitl.model import wind_components


def test_air_velocity_is_along_the_heading_and_horizontal():
    e, n = air_velocity(15.0, math.radians(90.0))
    assert (e, n) == pytest.approx((15.0, 0.0), abs=1e-12)
    e, n = air_velocity(15.0, 0.0, climb=4.0)  # climbing: less horizontal airspeed
    assert n == pytest.approx(math.sqrt(15.0**2 - 16.0)) and e == pytest.approx(0.0)


@given(st.floats(0.0, 20.0), st.floats(0.0, 360.0))
def test_meteo_convention_matches_the_simulator(speed, direction):
    """WIND's direction is where the wind comes from, as the stub's --wind SPEED,DIR."""
    e, n = wind_from_meteo(speed, direction)
    wn, we = wind_components(speed, direction)
    assert (e, n) == pytest.approx((we, wn), abs=1e-9)


def test_estimator_recovers_the_wind_from_heading_and_airspeed():
    w = (3.0, -4.0)
    est = WindEstimator(tau=5.0)
    for i in range(400):  # circling: the heading sweeps while the wind stays
        h = 0.25 * i * 0.1
        ae, an = air_velocity(15.0, h)
        est.update(i * 0.1, (ae + w[0], an + w[1], 0.0), 15.0, h)
    assert est.value == pytest.approx(w, abs=1e-9)
    assert est.speed == pytest.approx(5.0)


def test_estimator_prefers_the_autopilot_estimate_and_ignores_the_ground():
    est = WindEstimator(tau=10.0)
    est.update(0.0, (0.0, 0.0, 0.0), 0.0, 0.0, flying=False)  # parked: says nothing
    assert not est.valid and est.value == (0.0, 0.0)
    est.update(0.1, (20.0, 0.0, 0.0), 15.0, 0.0, wind=(1.0, 2.0))
    assert est.valid and est.value == (1.0, 2.0)
    est.update(10.1, (20.0, 0.0, 0.0), 15.0, 0.0, wind=(3.0, 2.0))  # low-passed, tau = 10 s
    assert est.value[0] == pytest.approx(1.0 + 2.0 * (1.0 - math.exp(-1.0)))


def test_estimator_filters_noise():
    import numpy as np

    rng = np.random.default_rng(0)
    est = WindEstimator(tau=20.0)
    for i in range(3000):
        h = 0.27 * i * 0.1
        ae, an = air_velocity(16.0, h)
        ve, vn = rng.normal(0.0, 0.5, 2)  # GPS velocity noise
        est.update(i * 0.1, (ae + 5.0 + ve, an + vn, 0.0), 16.0, h)
    assert est.value == pytest.approx((5.0, 0.0), abs=0.2)


def test_speed_window_and_ground_speed():
    assert speed_window(5.0, 10.0, 22.0, 1.0) == (16.0, 16.0)
    assert ground_speed(15.0, 0.0, 10.0, 22.0, 1.5) == 15.0  # calm: the mission's V0
    assert ground_speed(15.0, 3.0, 10.0, 22.0, 1.5) == 15.0  # a wind that fits changes nothing
    assert ground_speed(15.0, 4.0, 10.0, 22.0, 1.5) == 15.5  # downwind leg lifted off the floor
    assert ground_speed(20.0, 4.0, 10.0, 22.0, 1.5) == 16.5  # upwind leg kept off the ceiling
    # too much wind for any constant ground speed: the two legs share the envelope evenly
    V = ground_speed(15.0, 5.0, 10.0, 22.0, 1.5)
    assert V == 16.0 and (V - 5.0) - 10.0 == 22.0 - (V + 5.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-math.pi, math.pi), st.floats(11.0, 21.0),
       st.floats(0.0, 8.0), st.floats(0.0, 2 * math.pi))
def test_command_in_wind_is_about_the_air_velocity(ax, ay, heading, airspeed, wind, wdir):
    """With the heading known the airspeed changes by the acceleration along the heading, the
    command is a heading, and the same law as the ground-track command about the air velocity."""
    env, link = Envelope(), AutopilotSettings()
    ae, an = air_velocity(airspeed, heading)
    vel = (ae + wind * math.sin(wdir), an + wind * math.cos(wdir), 0.0)
    cmd = acceleration_to_command((ax, ay), vel, airspeed, 80.0, env, link, heading)
    ref = acceleration_to_command((ax, ay), (ae, an, 0.0), airspeed, 80.0, env, link)
    assert cmd.heading and not ref.heading
    assert cmd.airspeed == pytest.approx(ref.airspeed, abs=1e-9)
    assert cmd.course_deg == pytest.approx(ref.course_deg, abs=1e-9)
    a_t = ax * math.sin(heading) + ay * math.cos(heading)
    a_n = math.sin(heading) * ay - math.cos(heading) * ax  # left of the heading
    # Beyond the bank limit the turn is had by flying slower (commands.acceleration_to_command).
    cap = airspeed * env.max_lateral_accel / abs(a_n) if abs(a_n) > env.max_lateral_accel else math.inf
    assert cmd.airspeed == pytest.approx(min(max(min(airspeed + a_t * link.tau_speed, cap), 10.0), 22.0), abs=1e-9)
    assert guided_command("course", cmd).params[0] == 1.0  # GUIDED_CHANGE_HEADING type 1: heading
    assert guided_command("course", ref).params[0] == 0.0  # type 0: course over ground


def test_calm_air_command_is_the_same_with_or_without_the_heading():
    env, link = Envelope(), AutopilotSettings()
    for h in (0.0, 1.0, -2.5):
        vel = (15.0 * math.sin(h), 15.0 * math.cos(h), 0.0)
        a = acceleration_to_command((1.0, -2.0), vel, 15.0, 80.0, env, link, h)
        b = acceleration_to_command((1.0, -2.0), vel, 15.0, 80.0, env, link)
        assert (a.airspeed, a.course_deg) == pytest.approx((b.airspeed, b.course_deg), abs=1e-9)


BASE = """
[team]
sysids = [1, 2]
[origin]
lat = 43.5
lon = 1.4
[waiting]
center = { east = 0.0, north = 200.0 }
R0 = 60.0
omega0 = 0.25
[route]
waypoints = [{ east = 500.0, north = 300.0 }]
"""


def test_mission_wind_section():
    m = loads(BASE)
    assert m.wind.adapt_speed and m.wind.airspeed_margin == 1.5 and m.wind.filter_s == 20.0
    m = loads(BASE + "[wind]\nadapt_speed = false\nairspeed_margin = 0.5\nfilter_s = 30\n")
    assert not m.wind.adapt_speed and m.wind.airspeed_margin == 0.5 and m.wind.filter_s == 30.0
    with pytest.raises(MissionError, match=r"wind\.airspeed_margin"):
        loads(BASE + "[wind]\nairspeed_margin = 6.0\n")  # half of 10..22
    with pytest.raises(MissionError, match=r"wind\.filter_s"):
        loads(BASE + "[wind]\nfilter_s = 0\n")
    with pytest.raises(MissionError, match=r"wind\.gust"):
        loads(BASE + "[wind]\ngust = 1\n")
