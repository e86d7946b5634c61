"""The MAVLink adapter's pure parts: telemetry -> OwnState, URL checks, the autopilot clock."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from onboard.daemon import AutopilotClock
from onboard.mavlink_link import MavlinkUrlError, check_url
from onboard.mission import Origin
from onboard.telemetry import TelemetryFusion

ORIGIN = Origin(43.5637, 1.48, 150.0)
UNIX0 = 1_700_000_000.0


def _from(msg, sysid: int = 2, comp: int = 1):
    """A message as pymavlink would have parsed it from ``sysid``/``comp``."""
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    msg.pack(m)
    return m.decode(bytearray(msg.get_msgbuf()))


def heartbeat(mode: int = 15, armed: bool = True, mav_type: int = mav.MAV_TYPE_FIXED_WING, **kw):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return _from(mav.MAVLink_heartbeat_message(mav_type, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, 4, 3), **kw)


def position(boot_ms: int, lat: float, lon: float, alt: float, vn=15.0, ve=0.0, vd=0.0, **kw):
    return _from(mav.MAVLink_global_position_int_message(
        boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), round((alt - 150) * 1000),
        round(vn * 100), round(ve * 100), round(vd * 100), 9000), **kw)


def system_time(boot_ms: int, **kw):
    return _from(mav.MAVLink_system_time_message(int((UNIX0 + boot_ms / 1000) * 1e6), boot_ms), **kw)


def test_position_in_the_mission_frame_with_the_autopilots_time() -> None:
    f = TelemetryFusion(ORIGIN)
    assert not f.feed(heartbeat(), 0.0)
    assert f.sysid == 2 and f.mode == 15 and f.armed
    assert not f.feed(system_time(5000), 0.0)
    lat, lon, _ = ORIGIN.to_geodetic(100.0, 200.0, 0.0)
    assert f.feed(position(7250, lat, lon, 210.0, vn=12.0, ve=-3.0, vd=1.5), 0.1)
    f.feed(_from(mav.MAVLink_vfr_hud_message(16.5, 12.4, 90, 50, 210.0, -1.5)), 0.1)
    own = f.own_state()
    assert own.t == pytest.approx(UNIX0 + 7.25)
    assert own.pos[0] == pytest.approx(100.0, abs=0.02) and own.pos[1] == pytest.approx(200.0, abs=0.02)
    assert own.pos[2] == pytest.approx(60.0, abs=0.01)
    assert own.vel == pytest.approx((-3.0, 12.0, -1.5))
    assert own.airspeed == pytest.approx(16.5) and own.position_valid and own.flying
    assert own.heading is None and own.wind is None  # not heard yet: the core flies as in calm air
    f.feed(_from(mav.MAVLink_attitude_message(7300, 0.1, 0.05, -1.2, 0, 0, 0)), 0.2)
    f.feed(_from(mav.MAVLink_wind_message(90.0, 5.0, 0.0)), 0.2)  # 5 m/s from the east
    own = f.own_state()
    assert own.heading == pytest.approx(-1.2) and own.wind == pytest.approx((-5.0, 0.0))


def test_zero_position_and_lost_fix_are_invalid() -> None:
    f = TelemetryFusion(ORIGIN)
    f.feed(heartbeat(), 0.0)
    f.feed(system_time(1000), 0.0)
    f.feed(position(1100, 0.0, 0.0, 0.0), 0.0)  # ArduPlane before its estimator has an origin
    assert not f.own_state().position_valid
    f.feed(position(1200, 43.56, 1.48, 200.0), 0.1)
    assert f.own_state().position_valid
    f.feed(_from(mav.MAVLink_gps_raw_int_message(0, 1, 0, 0, 0, 0, 0, 0, 0, 0)), 0.2)  # fix lost
    assert not f.own_state().position_valid


def test_other_systems_and_companions_are_not_our_aircraft() -> None:
    f = TelemetryFusion(ORIGIN, autopilot_sysid=2)
    f.feed(heartbeat(mav_type=mav.MAV_TYPE_GCS, sysid=255), 0.0)
    f.feed(heartbeat(sysid=3, mode=11), 0.0)
    f.feed(heartbeat(sysid=2, comp=191, mode=11), 0.0)
    assert f.mode is None and f.ignored == 2
    f.feed(heartbeat(sysid=2, mode=12), 0.0)
    assert f.mode == 12
    assert not f.feed(position(100, 43.0, 1.0, 100.0, sysid=3), 0.0)
    assert f.position is None


@pytest.mark.parametrize("url, expect", [
    ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760"),
    ("udpout:10.0.0.2:14550", "udpout:10.0.0.2:14550"),
    ("udp:0.0.0.0:14550", "udp:0.0.0.0:14550"),
    ("/dev/ttyUSB0,57600", "/dev/ttyUSB0,57600"),
    ("serial:/dev/ttyACM0:115200", "/dev/ttyACM0,115200"),
])
def test_urls_pymavlink_takes(url: str, expect: str) -> None:
    assert check_url(url) == expect


@pytest.mark.parametrize("url", ["http://x", "tcp:127.0.0.1", "tcp:host:99999", "5760", "udpout:h:port", ""])
def test_bad_urls_are_refused_by_name(url: str) -> None:
    with pytest.raises(MavlinkUrlError, match="--mavlink"):
        check_url(url)


def test_autopilot_clock_follows_a_faster_autopilot() -> None:
    c = AutopilotClock()
    for i in range(30):  # the SITL at 8x: 0.1 s of its time every 12.5 ms of wall time
        c.observe(100.0 + i * 0.0125, UNIX0 + i * 0.1)
    assert c.rate() == pytest.approx(8.0)
    assert c.now(wall=100.0 + 29 * 0.0125 + 0.05) == pytest.approx(UNIX0 + 2.9 + 0.4)
    assert c.now(wall=200.0) == pytest.approx(UNIX0 + 2.9 + 8.0)  # extrapolation capped at 1 s of wall


def test_autopilot_clock_reads_the_least_delayed_message() -> None:
    """Messages late by 0-80 ms at random: the clock stays within 10 ms of the autopilot's
    (read off each last message, it was up to 80 ms off)."""
    import random

    rng = random.Random(1)
    c = AutopilotClock()
    worst = 0.0
    for i in range(300):
        t = 1_700_000_000.0 + 0.1 * i  # the autopilot's stamp
        wall = 50.0 + 0.1 * i + rng.uniform(0.0, 0.08)  # when it reached us
        c.observe(wall, t)
        if i > 20:
            worst = max(worst, abs(c.now(wall) - (t + (wall - 50.0 - 0.1 * i))))
    assert worst <= 0.010
