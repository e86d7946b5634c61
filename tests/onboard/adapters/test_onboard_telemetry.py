"""The MAVLink adapter's pure parts: telemetry -> OwnState, URL checks, the autopilot clock."""

from __future__ import annotations

import itertools

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from onboard.adapters.daemon import AutopilotClock
from onboard.adapters.mavlink_link import MavlinkUrlError, check_url
from onboard.adapters.telemetry import TelemetryFusion
from onboard.mission import Origin
from protocol.ardupilot import MavCmd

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


# ---------------------------------------------------------------------------------------------
# Nothing impossible reaches the controller: per-field refusals, counted.

LAT0, LON0, _ = ORIGIN.to_geodetic(0.0, 200.0, 0.0)
ALT0 = 210.0  # m AMSL, 60 m above the origin


def flying_fusion(boot_ms: int = 10_000) -> TelemetryFusion:
    """A fusion that has heard a heartbeat, the clock and one good position at ``boot_ms``."""
    f = TelemetryFusion(ORIGIN)
    f.feed(heartbeat(), 0.0)
    f.feed(system_time(boot_ms - 500), 0.0)
    assert f.feed(position(boot_ms, LAT0, LON0, ALT0), 0.0)
    f.feed(_from(mav.MAVLink_vfr_hud_message(15.0, 15.0, 0, 50, ALT0, 0.0)), 0.0)
    f.feed(_from(mav.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.5, 0, 0, 0)), 0.0)
    return f


def fly(f: TelemetryFusion, boot_ms: int, n: int, north: float = 0.0, speed: float = 15.0,
        wall: float | None = None) -> list[bool]:
    """n positions 0.1 s apart flying north at ``speed`` from ``north`` m past the start; the ticks."""
    out = []
    for i in range(n):
        lat, lon, _ = ORIGIN.to_geodetic(0.0, 200.0 + north + speed * 0.1 * i, 0.0)
        t = boot_ms + 100 * i
        out.append(f.feed(position(t, lat, lon, ALT0, vn=speed), (wall if wall is not None else t / 1000)))
    return out


def finite_state(f: TelemetryFusion) -> None:
    import math

    own = f.own_state()
    values = [own.t, *own.pos, *own.vel, own.airspeed]
    values += [] if own.heading is None else [own.heading]
    values += [] if own.wind is None else list(own.wind)
    assert all(math.isfinite(v) for v in values), own


@pytest.mark.parametrize("airspeed", [float("inf"), float("-inf"), float("nan"), -1.0, 66.1, 3.4e38])
def test_impossible_airspeed_is_refused_and_counted(airspeed: float) -> None:
    f = flying_fusion()
    f.feed(_from(mav.MAVLink_vfr_hud_message(airspeed, 15.0, 0, 50, ALT0, 0.0)), 0.1)
    assert f.rejected == {"airspeed": 1}
    assert f.own_state().airspeed == 15.0  # the last good one
    finite_state(f)
    f.feed(_from(mav.MAVLink_vfr_hud_message(65.9, 15.0, 0, 50, ALT0, 0.0)), 0.2)  # < 3 x 22 m/s: possible
    assert f.own_state().airspeed == pytest.approx(65.9, abs=1e-4) and f.rejected == {"airspeed": 1}


@pytest.mark.parametrize("yaw", [float("nan"), float("inf"), 7.0])
def test_impossible_yaw_and_wind_are_refused(yaw: float) -> None:
    f = flying_fusion()
    f.feed(_from(mav.MAVLink_attitude_message(10_050, 0.0, 0.0, yaw, 0, 0, 0)), 0.1)
    f.feed(_from(mav.MAVLink_wind_message(float("nan"), 5.0, 0.0)), 0.1)
    f.feed(_from(mav.MAVLink_wind_message(90.0, float("inf"), 0.0)), 0.1)
    f.feed(_from(mav.MAVLink_wind_message(90.0, 500.0, 0.0)), 0.1)
    assert f.rejected == {"yaw": 1, "wind": 3}
    own = f.own_state()
    assert own.heading == pytest.approx(0.5) and own.wind is None
    finite_state(f)


@pytest.mark.parametrize(("field", "value"), [
    ("lat", 2**31 - 1), ("lon", 2**31 - 1), ("lat", 900_000_001), ("lon", -1_800_000_001),
    ("alt", 2**31 - 1), ("alt", 50_000_000), ("alt", -5_000_000), ("relative_alt", 2**31 - 1),
])
def test_impossible_position_is_not_a_tick_then_invalid(field: str, value: int) -> None:
    f = flying_fusion()
    good = f.own_state()
    ticks = []
    for i in range(1, 16):  # 1.5 s of garbage
        msg = position(10_000 + 100 * i, LAT0, LON0, ALT0)
        setattr(msg, field, value)
        ticks.append(f.feed(msg, 10.0 + 0.1 * i))
    assert f.rejected == {"position": 15}
    # Skipped while a good position is less than HOLD_S old; then ticks with the position invalid,
    # which the daemon answers with LOITER rather than flying on its last setpoint.
    assert ticks[:10] == [False] * 10 and all(ticks[10:])
    own = f.own_state()
    assert not own.position_valid and own.pos == (0.0, 0.0, 0.0)
    assert own.t == pytest.approx(good.t + 1.5)
    finite_state(f)
    assert fly(f, 11_600, 1) == [True] and f.own_state().position_valid  # good again: valid again


@pytest.mark.parametrize(("vx", "vz"), [(2**15 - 1, 0), (-(2**15) + 1, 0), (6700, 0), (1500, 1600), (1500, -2**15 + 1)])
def test_impossible_velocity_is_replaced_by_the_last_good_one_for_a_second(vx: int, vz: int) -> None:
    f = flying_fusion()
    for i in range(1, 16):
        msg = position(10_000 + 100 * i, LAT0, LON0, ALT0)
        msg.vx, msg.vz = vx, vz
        assert f.feed(msg, 10.0 + 0.1 * i)
        own = f.own_state()
        finite_state(f)
        if i <= 10:
            assert own.vel == pytest.approx((0.0, 15.0, 0.0)) and own.position_valid
        else:
            assert not own.position_valid
    assert f.rejected == {"velocity": 15}


def test_a_position_jump_is_skipped_and_a_true_one_believed_after_a_second() -> None:
    f = flying_fusion()
    assert fly(f, 10_100, 5, north=1.5) == [True] * 5
    # A single 5 km glitch, then back on track: skipped, counted, nothing else.
    lat, lon, _ = ORIGIN.to_geodetic(5000.0, 200.0, 0.0)
    assert not f.feed(position(10_600, lat, lon, ALT0), 10.6)
    assert fly(f, 10_700, 3, north=10.5) == [True] * 3
    assert f.rejected == {"position_jump": 1} and f.position_rebases == 0
    assert f.own_state().pos[0] == pytest.approx(0.0, abs=0.5)
    # An EKF reset that stays: believed once it has held for CONFIRM_S (1 s) of samples.
    ticks = []
    for i in range(15):
        lat, lon, _ = ORIGIN.to_geodetic(800.0, 200.0 + 1.5 * i, 0.0)
        ticks.append(f.feed(position(11_000 + 100 * i, lat, lon, ALT0), 11.0 + 0.1 * i))
    assert ticks[:10] == [False] * 10 and all(ticks[10:])
    assert f.position_rebases == 1 and f.rejected == {"position_jump": 11}
    assert f.own_state().pos[0] == pytest.approx(800.0, abs=0.5)


def test_what_the_envelope_allows_between_two_samples_is_not_a_jump() -> None:
    f = flying_fusion()
    # 3 x 22 m/s over 2 s (a lost sample or two) plus 30 m of GPS correction: 162 m.
    lat, lon, _ = ORIGIN.to_geodetic(0.0, 200.0 + 160.0, 0.0)
    assert f.feed(position(12_000, lat, lon, ALT0), 12.0)
    lat, lon, _ = ORIGIN.to_geodetic(0.0, 200.0 + 160.0 + 200.0, 0.0)
    assert not f.feed(position(12_100, lat, lon, ALT0), 12.1)  # 200 m in 0.1 s is not
    assert not f.feed(position(12_200, lat, lon, ALT0 + 100.0), 12.2)  # nor 100 m up
    assert f.rejected == {"position_jump": 2}


def test_duplicate_reordered_and_runaway_time_boot_ms_are_not_ticks() -> None:
    f = flying_fusion()
    assert fly(f, 10_100, 3) == [True] * 3
    t_last = f.time()
    assert not f.feed(position(10_300, LAT0, LON0, ALT0), 10.3)  # the same sample again
    assert not f.feed(position(10_200, LAT0, LON0, ALT0), 10.3)  # an older one
    assert not f.feed(position(2**32 - 1, LAT0, LON0, ALT0), 10.35)  # 49 days ahead, 50 ms of wall later
    assert f.time() == t_last
    assert fly(f, 10_400, 2, north=4.5) == [True, True]
    assert f.time() == pytest.approx(t_last + 0.2)
    assert f.rejected == {"time_boot_ms": 2, "position_jump": 1}


def test_a_reboot_of_the_autopilot_keeps_the_time_moving_forward() -> None:
    f = flying_fusion(boot_ms=600_000)
    assert fly(f, 600_100, 5, north=1.5, wall=None) == [True] * 5
    t_before = f.time()
    # Rebooted: time_boot_ms starts again near 0; the positions go on.
    times = []
    for i in range(20):
        lat, lon, _ = ORIGIN.to_geodetic(0.0, 200.0 + 9.0 + 1.5 * i, 0.0)
        if f.feed(position(3_000 + 100 * i, lat, lon, ALT0), 601.0 + 0.1 * i):
            times.append(f.time())
    assert len(times) == 10 and f.position_rebases == 1
    assert times[0] > t_before and times == sorted(times)
    assert times[0] - t_before == pytest.approx(1.5, abs=0.2)  # the wall time that passed, no more


def test_system_time_jumps_are_ignored_until_confirmed_then_reported_once() -> None:
    f = flying_fusion(boot_ms=10_000)
    fly(f, 10_100, 1)
    t0 = f.time()
    # A glitch of an hour ahead and one of an hour back: ignored, counted.
    for step in (3600.0, -3600.0):
        m = mav.MAVLink_system_time_message(int((UNIX0 + step + 10.2) * 1e6), 10_200)
        f.feed(_from(m), 10.2)
    assert f.rejected == {"system_time": 2} and f.take_clock_rebase() is None
    assert f.clock_jumps == 2 and f.take_clock_jump() == pytest.approx(-3600.0) and f.take_clock_jump() is None
    assert fly(f, 10_200, 1, north=1.5) == [True] and f.time() == pytest.approx(t0 + 0.1)
    # The GPS time really moved 100 s on: believed after CLOCK_CONFIRM_S (5 s) of agreement.
    for k in range(7):
        boot = 11_000 + 1000 * k
        f.feed(_from(mav.MAVLink_system_time_message(int((UNIX0 + 100.0 + boot / 1000) * 1e6), boot)), boot / 1000)
        if k < 5:
            assert f.clock_rebases == 0
    assert f.clock_rebases == 1 and f.rejected == {"system_time": 8} and f.clock_jumps == 3
    assert f.take_clock_jump() == pytest.approx(100.0)  # seen at its first SYSTEM_TIME
    assert f.take_clock_rebase() == pytest.approx(100.0)
    assert f.take_clock_rebase() is None  # reported once
    fly(f, 17_100, 1, north=106.5)
    assert f.time() == pytest.approx(UNIX0 + 100.0 + 17.1)
    assert f.steady_time() == pytest.approx(UNIX0 + 17.1)  # the loop's clock never moved


def test_a_day_long_clock_glitch_of_4_s_is_never_believed_one_of_8_s_is_then_undone() -> None:
    """SYSTEM_TIME a day ahead for 4 s, then for 8 s (1 Hz, as the autopilot sends it): the
    first is refused and counted; the second is believed after 5 s and undone 5 s after it ends.
    The time the daemon paces its loop by (steady_time) moves in 0.1-s steps throughout."""
    day = 86_400.0
    f = flying_fusion(boot_ms=10_000)
    glitches = [(12_000, 16_000), (30_000, 38_000)]  # [start, end) in time_boot_ms
    steady, unix, steps = [], [], []
    for i in range(1, 400):  # 40 s of positions at 10 Hz, SYSTEM_TIME every second
        boot = 10_000 + 100 * i
        if boot % 1000 == 0:
            ahead = any(a <= boot < b for a, b in glitches)
            us = int((UNIX0 + boot / 1000 + (day if ahead else 0.0)) * 1e6)
            f.feed(_from(mav.MAVLink_system_time_message(us, boot)), boot / 1000)
        assert fly(f, boot, 1, north=1.5 * i) == [True]
        steady.append(f.steady_time())
        unix.append(f.time())
        step = f.take_clock_rebase()
        if step is not None:
            steps.append((boot, step))
    assert min(b - a for a, b in itertools.pairwise(steady)) == pytest.approx(0.1, abs=1e-6)
    assert max(b - a for a, b in itertools.pairwise(steady)) == pytest.approx(0.1, abs=1e-6)
    # Refused: the 4 a day ahead, 6 of the 8 (the 6th re-bases), then 6 on time (the 6th re-bases back).
    assert f.rejected == {"system_time": 4 + 6 + 6} and f.clock_jumps == 3 and f.clock_rebases == 2
    assert [b for b, _ in steps] == [35_000, 43_000]  # 5 s after each jump was first seen
    assert [s for _, s in steps] == [pytest.approx(day), pytest.approx(-day)]
    ahead = [u - s for u, s in zip(unix, steady, strict=True) if u - s > 1.0]
    assert len(ahead) == 80  # 8 s of the time a day ahead, from 35 s to 43 s
    finite_state(f)


def test_system_time_drift_is_slewed_never_stepped_back() -> None:
    f = flying_fusion(boot_ms=10_000)
    times = []
    for k in range(30):  # the autopilot's clock 1.5 s behind its first SYSTEM_TIME, every second
        boot = 10_100 + 1000 * k
        f.feed(_from(mav.MAVLink_system_time_message(int((UNIX0 - 1.5 + boot / 1000) * 1e6), boot)), boot / 1000)
        for j in range(10):
            lat, lon, _ = ORIGIN.to_geodetic(0.0, 200.0 + 15.0 * (k + j / 10), 0.0)
            if f.feed(position(boot + 100 * j, lat, lon, ALT0), (boot + 100 * j) / 1000):
                times.append(f.time())
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert min(steps) == pytest.approx(0.05, abs=1e-5) and max(steps) == pytest.approx(0.1, abs=1e-5)
    assert f.clock_rebases == 0 and "system_time" not in f.rejected
    assert f.unix_minus_boot == pytest.approx(UNIX0 - 1.5, abs=1e-5)  # 30 x 50 ms: all of it
    # Ahead by 1.5 s: taken at once (the time only moves forward).
    f.feed(_from(mav.MAVLink_system_time_message(int((UNIX0 + 41.0) * 1e6), 41_000)), 41.0)
    assert f.unix_minus_boot == pytest.approx(UNIX0, abs=1e-5) and f.clock_rebases == 0


def test_fuzzed_telemetry_never_raises_nor_gives_a_non_finite_state() -> None:
    import random

    rng = random.Random(7)
    bad = [float("nan"), float("inf"), float("-inf"), 3.4e38, -3.4e38, 0.0, -1.0, 1e9]
    f = flying_fusion()
    for i in range(3000):
        boot = 10_100 + 100 * i
        kind = rng.randrange(6)
        if kind == 0:
            msg = position(boot, LAT0, LON0, ALT0, vn=15.0)
            for fld, hi in (("lat", 2**31 - 1), ("lon", 2**31 - 1), ("alt", 2**31 - 1),
                            ("relative_alt", 2**31 - 1), ("vx", 2**15 - 1), ("vz", 2**15 - 1),
                            ("hdg", 65535), ("time_boot_ms", 2**32 - 1)):
                if rng.random() < 0.2:
                    setattr(msg, fld, rng.randint(-hi - 1 if fld not in ("hdg", "time_boot_ms") else 0, hi))
            f.feed(msg, boot / 1000)
        elif kind == 1:
            f.feed(_from(mav.MAVLink_vfr_hud_message(rng.choice(bad), 0, 0, 0, 0, 0)), boot / 1000)
        elif kind == 2:
            f.feed(_from(mav.MAVLink_attitude_message(boot, 0, 0, rng.choice(bad), 0, 0, 0)), boot / 1000)
        elif kind == 3:
            f.feed(_from(mav.MAVLink_wind_message(rng.choice(bad), rng.choice(bad), 0)), boot / 1000)
        elif kind == 4:
            us = rng.choice([0, 1, 2**64 - 1, int((UNIX0 + rng.uniform(-1e6, 1e6)) * 1e6)])
            f.feed(_from(mav.MAVLink_system_time_message(us, boot)), boot / 1000)
        else:
            f.feed(position(boot, LAT0, LON0, ALT0, vn=0.0), boot / 1000)
        finite_state(f)
    assert sum(f.rejected.values()) > 1000


# ---------------------------------------------------------------------------------------------
# No command with a non-finite parameter leaves the link.


class _Wire:
    """Stands for pymavlink's connection: its ``mav`` packs into ``data``."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.mav = mav.MAVLink(self, srcSystem=255, srcComponent=191)

    def write(self, b: bytes) -> None:
        self.data += b


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_commands_are_refused_counted_and_logged_once(bad: float, caplog) -> None:
    from onboard.adapters.mavlink_link import LinkConfig, MavlinkLink
    from onboard.agent.interface import MavCommand

    link = MavlinkLink(LinkConfig("tcp:127.0.0.1:5760"))
    link.conn = _Wire()
    speed = MavCommand(MavCmd.GUIDED_CHANGE_SPEED, (0.0, bad, 0.0, 0.0, 0.0, 0.0, 0.0))  # GUIDED_CHANGE_SPEED
    heading = MavCommand(MavCmd.GUIDED_CHANGE_HEADING, (0.0, bad, 5.0, 0.0, 0.0, 0.0, 0.0))
    reposition = MavCommand(MavCmd.DO_REPOSITION, (0.0, 0.0, 0.0, 0.0, bad, 1.48, 100.0), is_int=True)
    far = MavCommand(MavCmd.DO_REPOSITION, (0.0, 0.0, 0.0, 0.0, 400.0, 1.48, 100.0), is_int=True)  # x beyond int32
    with caplog.at_level("ERROR", logger="vlswarm.mavlink"):
        for _ in range(5):
            for c in (speed, heading, reposition, far):
                assert link.send_command(1, c) is False
        assert not link.set_param(1, "TKOFF_ALT", bad)
        assert not link.send_roll(1, bad)
    assert link.conn.data == b""  # not a byte
    assert link.sent == 0 and sum(link.refused.values()) == 22 and len(link.refused) == 6
    assert len(caplog.records) == 6  # once per reason
    assert link.send_command(1, MavCommand(MavCmd.GUIDED_CHANGE_SPEED, (0.0, 15.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    assert link.sent == 1 and len(link.conn.data) > 0


def test_impossible_roll_and_home_are_refused() -> None:
    f = flying_fusion()
    f.feed(_from(mav.MAVLink_attitude_message(10_050, 0.3, 0.0, 0.5, 0, 0, 0)), 0.1)
    f.feed(_from(mav.MAVLink_attitude_message(10_100, float("nan"), 0.0, 0.5, 0, 0, 0)), 0.1)
    f.feed(_from(mav.MAVLink_attitude_message(10_150, 4.0, 0.0, 0.5, 0, 0, 0)), 0.1)
    assert f.rejected == {"roll": 2} and f.own_state().roll == pytest.approx(0.3)

    def home(alt_mm: int):
        return _from(mav.MAVLink_home_position_message(round(LAT0 * 1e7), round(LON0 * 1e7), alt_mm, 0, 0, 0,
                                                       (1, 0, 0, 0), 0, 0, 0))

    f.feed(home(150_500), 0.2)
    f.feed(home(2**31 - 1), 0.2)
    f.feed(home(-2**31), 0.2)
    assert f.home_amsl == pytest.approx(150.5) and f.rejected == {"roll": 2, "home": 2}


def test_arduplane_boot_altitude_of_zero_is_not_a_jump() -> None:
    # ArduPlane SITL's first positions (seen in its tlog): lat/lon already home, alt and
    # relative_alt about 0 for 0.1 s, then 150 m AMSL. Not a 150 m climb in 0.1 s.
    f = TelemetryFusion(ORIGIN)
    f.feed(heartbeat(), 0.0)
    f.feed(system_time(9_000), 0.0)
    boot = position(10_044, 43.5627099, 1.4795049, 150.0)
    boot.alt, boot.relative_alt = -50, -59
    assert f.feed(boot, 10.04)
    assert f.feed(position(10_145, 43.5627099, 1.4795049, 150.09), 10.15)
    assert f.rejected == {} and f.position.alt == pytest.approx(150.09)
