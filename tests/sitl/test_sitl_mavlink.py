"""Real MAVLink over TCP with pymavlink: what a GCS or the companion sees of a stub vehicle."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil
from support import SPEEDUP, fly_to_altitude, wait_until

from protocol.ardupilot import MavCmd

M = mavutil.mavlink
pytestmark = pytest.mark.integration


def course_deg(m) -> float:
    return math.degrees(math.atan2(m.vy, m.vx)) % 360.0


def test_heartbeat_fields_and_ports(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(3)
    for v in h.swarm.vehicles:
        assert v.port == h.swarm.base_port + 10 * (v.sysid - 1)
        g = gcs_factory(v.port)
        hb = g.msg("HEARTBEAT")
        assert hb.get_srcSystem() == v.sysid and hb.get_srcComponent() == 1
        assert hb.type == M.MAV_TYPE_FIXED_WING
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.custom_mode == 0  # MANUAL at boot
        assert g.conn.mavlink20()  # MAVLink 2 framing


def test_startup_streams_params_mission_timesync(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1, settle_s=20.0)
    g = gcs_factory(h.swarm.base_port)
    gpi = g.wait_msg("GLOBAL_POSITION_INT")
    assert gpi.lat == 0 and gpi.lon == 0  # estimator not settled yet
    g.wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat) > 1e7, timeout=30 / SPEEDUP + 5)
    st = g.wait_msg("SYSTEM_TIME")
    assert abs(st.time_unix_usec / 1e6 - time.time()) < 600  # a plausible UNIX time
    for t in ("SYS_STATUS", "GPS_RAW_INT", "ATTITUDE", "VFR_HUD"):
        g.wait_msg(t)
    # REQUEST_MESSAGE / AUTOPILOT_VERSION / HOME_POSITION
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    av = g.wait_msg("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    # HOME_POSITION comes a second after the position (1.0 s on ArduPlane SITL): FAILED until then.
    wait_until(lambda: g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == 0,
               5, "home set")
    assert g.wait_msg("HOME_POSITION").latitude == pytest.approx(gpi_lat(g), abs=10)
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_DENIED
    # Parameters: list, read, set.
    g.conn.mav.param_request_list_send(1, 1)
    g.wait_msg("PARAM_VALUE", lambda m: m.param_index == m.param_count - 1)
    g.conn.mav.param_request_read_send(1, 1, b"WP_LOITER_RAD", -1)
    assert g.wait_msg("PARAM_VALUE", lambda m: m.param_id == "WP_LOITER_RAD").param_value == 60
    g.conn.mav.param_set_send(1, 1, b"TKOFF_ALT", 42.0, M.MAV_PARAM_TYPE_REAL32)
    g.wait_msg("PARAM_VALUE", lambda m: m.param_id == "TKOFF_ALT" and m.param_value == 42.0)
    assert h.call(lambda: h.swarm.vehicle(1).ap.get_param("TKOFF_ALT")) == 42.0
    # Mission: only home; uploads refused cleanly.
    g.conn.mav.mission_request_list_send(1, 1, 0)
    assert g.wait_msg("MISSION_COUNT").count == 1
    g.conn.mav.mission_count_send(1, 1, 3, 0)
    assert g.wait_msg("MISSION_ACK").type == M.MAV_MISSION_DENIED
    # TIMESYNC answered with the request's ts1.
    g.conn.mav.timesync_send(0, 123456789)
    assert g.wait_msg("TIMESYNC", lambda m: m.ts1 == 123456789).tc1 > 0


def gpi_lat(g) -> int:
    return g.msg("GLOBAL_POSITION_INT").lat


def test_stream_rates_follow_requests(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1)
    g = gcs_factory(h.swarm.base_port)
    assert g.rate(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10) == 0
    g.conn.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_EXTRA1, 5, 1)  # ATTITUDE 5 Hz
    time.sleep(0.3)  # let the new rates settle before counting (not a wait for a condition)
    c0, a0, s0 = g.counts.get("GLOBAL_POSITION_INT", 0), g.counts.get("ATTITUDE", 0), \
        g.msg("SYSTEM_TIME").time_boot_ms
    wait_until(lambda: g.msg("SYSTEM_TIME").time_boot_ms - s0 >= 20000, 10, "20 sim s")
    sim_s = (g.msg("SYSTEM_TIME").time_boot_ms - s0) / 1000.0
    assert (g.counts["GLOBAL_POSITION_INT"] - c0) / sim_s == pytest.approx(10.0, rel=0.1)
    assert (g.counts["ATTITUDE"] - a0) / sim_s == pytest.approx(5.0, rel=0.1)
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1) == 0


def test_speedup_holds(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1, speedup=8.0)
    g = gcs_factory(h.swarm.base_port)
    t0 = g.wait_msg("SYSTEM_TIME")
    w0 = time.monotonic()
    wait_until(lambda: g.msg("SYSTEM_TIME").time_boot_ms - t0.time_boot_ms > 24000, 10, "time")
    m = g.msg("SYSTEM_TIME")
    ratio = (m.time_boot_ms - t0.time_boot_ms) / 1000.0 / (time.monotonic() - w0)
    assert ratio == pytest.approx(8.0, rel=0.05)


def test_takeoff_then_guided_slews(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1)
    g = gcs_factory(h.swarm.base_port)
    fly_to_altitude(g, 30.0)
    assert g.wait_msg("HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    # Refused outside GUIDED (here TAKEOFF, then LOITER).
    assert g.set_mode(12) == 0
    g.wait_msg("HEARTBEAT", lambda m: m.custom_mode == 12)
    assert g.command(MavCmd.GUIDED_CHANGE_SPEED, 0, 26) == M.MAV_RESULT_FAILED
    assert g.command(MavCmd.GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 50) == M.MAV_RESULT_FAILED
    assert g.command(MavCmd.GUIDED_CHANGE_HEADING, 0, 90, 5) == M.MAV_RESULT_FAILED
    assert g.set_mode(15) == 0
    g.wait_msg("HEARTBEAT", lambda m: m.custom_mode == 15)
    assert g.command(MavCmd.GUIDED_CHANGE_HEADING, 0, 270, 5) == 0
    assert g.command(MavCmd.GUIDED_CHANGE_SPEED, 0, 28, 0) == 0
    assert g.command_int(MavCmd.GUIDED_CHANGE_ALTITUDE, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=50.0) == 0
    t0 = g.msg("GLOBAL_POSITION_INT").time_boot_ms
    # Envelope: 180 deg of turn at ~27 deg bank, +6 m/s at a 3 s lag, +20 m at 4 m/s: 25 s.
    g.wait_msg("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms - t0 > 25000, timeout=10)
    m = g.msg("GLOBAL_POSITION_INT")
    err = (course_deg(m) - 270.0 + 180.0) % 360.0 - 180.0
    assert abs(err) < 3.0
    assert m.relative_alt / 1000.0 == pytest.approx(50.0, abs=3.0)
    assert g.msg("VFR_HUD").airspeed == pytest.approx(28.0, abs=1.0)
    # Persistence: still held 30 simulated seconds later.
    g.wait_msg("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms - t0 > 55000, timeout=10)
    m = g.msg("GLOBAL_POSITION_INT")
    assert abs((course_deg(m) - 270.0 + 180.0) % 360.0 - 180.0) < 3.0
    assert g.command(MavCmd.DO_REPOSITION, 0, 0, 0, 0, 43.57, 1.48, 50) == M.MAV_RESULT_UNSUPPORTED  # as LONG


def test_gcs_failsafe_fires_when_heartbeats_stop(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1, params={"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 1})
    g = gcs_factory(h.swarm.base_port)  # heartbeats as sysid 255 = MAV_GCS_SYSID
    fly_to_altitude(g, 30.0)
    assert g.set_mode(15) == 0
    g.wait_msg("HEARTBEAT", lambda m: m.custom_mode == 15)
    assert g.rate(M.MAVLINK_MSG_ID_SYSTEM_TIME, 10) == 0  # a 0.1 s resolution clock
    n = g.counts["SYSTEM_TIME"]
    wait_until(lambda: g.counts["SYSTEM_TIME"] > n + 2, 5, "10 Hz SYSTEM_TIME")
    t_stop = g.msg("SYSTEM_TIME").time_boot_ms
    g.keep = True
    g.heartbeat = False
    hb = g.wait_msg("HEARTBEAT", lambda m: m.custom_mode == 11, timeout=20 / SPEEDUP + 5)
    dt = (g.msg("SYSTEM_TIME").time_boot_ms - t_stop) / 1000.0
    # FS_LONG_TIMEOUT = 5 s after the last heartbeat (sent up to 1 s before t_stop), seen
    # at the next 1 Hz HEARTBEAT of the vehicle.
    assert 4.0 <= dt <= 7.0
    assert hb.system_status == M.MAV_STATE_CRITICAL
    texts = [m.text for m in list(g.received) if m.get_type() == "STATUSTEXT"]
    assert "GCS Failsafe On" in texts
