"""Bad input: garbage, bad CRCs, truncated frames, unknown ids, NaN parameters, clients that
connect and go at once. The vehicle ignores or refuses, counts, and keeps serving everyone."""

from __future__ import annotations

import math
import socket

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2
from support import wait_until

from protocol.ardupilot import MavCmd

M = mavutil.mavlink
pytestmark = pytest.mark.integration


def frame(msg, sysid: int = 255) -> bytes:
    enc = mav2.MAVLink(None, srcSystem=sysid, srcComponent=190)
    return msg.pack(enc)


def still_serving(g, sysid_port_gcs) -> None:
    """The vehicle answers a command and keeps streaming to the other client."""
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    n = sysid_port_gcs.counts.get("HEARTBEAT", 0)
    wait_until(lambda: sysid_port_gcs.counts.get("HEARTBEAT", 0) > n + 1, 5, "heartbeats")


def test_garbage_bad_crc_truncated_unknown(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1)
    port = h.swarm.base_port
    other = gcs_factory(port)
    hb = frame(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    bad_crc = bytearray(hb)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(frame(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
    unknown[7:10] = b"\x39\x30\x00"  # msgid 12345: not in the dialect
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(bytes(range(256)) * 8)  # garbage, including fake start bytes
        s.sendall(bytes(bad_crc) * 5)
        s.sendall(hb[:7])  # truncated frame...
        s.sendall(bytes(unknown) * 3)  # ...followed by frames of an unknown id
        s.sendall(b"\xfd" + b"\x00" * 300)
        s.sendall(hb * 20)  # and then good frames: the parser resynchronises
        stats = h.swarm.vehicle(1).stats
        wait_until(lambda: h.call(lambda: stats.bad_data) > 0, 5, "bad data counted")
        wait_until(lambda: h.call(lambda: stats.unknown_id) > 0, 5, "unknown ids counted")
        s.sendall(hb * 5)
        wait_until(lambda: h.call(lambda: stats.received) >= 5, 5, "good frames after garbage")
    still_serving(other, other)
    assert h.call(lambda: stats.errors) == 0


def test_nan_and_out_of_range_params_refused(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(1)
    g = gcs_factory(h.swarm.base_port)
    g.wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat) > 1e7, timeout=10)
    assert g.set_mode(15) == 0
    nan = math.nan
    assert g.command(MavCmd.GUIDED_CHANGE_SPEED, 0, nan) == M.MAV_RESULT_FAILED
    assert g.command(MavCmd.GUIDED_CHANGE_SPEED, nan, 20) == M.MAV_RESULT_DENIED
    assert g.command(MavCmd.GUIDED_CHANGE_HEADING, 0, nan, 5) == M.MAV_RESULT_DENIED
    assert g.command(MavCmd.GUIDED_CHANGE_HEADING, 0, 1e9, 5) == M.MAV_RESULT_DENIED
    assert g.command(MavCmd.GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, nan) == M.MAV_RESULT_DENIED
    assert g.command(M.MAV_CMD_DO_SET_MODE, nan, nan) == M.MAV_RESULT_FAILED
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, nan) == M.MAV_RESULT_UNSUPPORTED
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, nan, 1e5) == M.MAV_RESULT_DENIED
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, math.inf) == M.MAV_RESULT_DENIED
    assert g.command(31337) == M.MAV_RESULT_UNSUPPORTED
    assert g.command_int(MavCmd.DO_REPOSITION, 99, p2=1, x=10**9, y=0, z=nan) == M.MAV_RESULT_DENIED
    g.conn.mav.param_set_send(1, 1, b"TKOFF_ALT", nan, M.MAV_PARAM_TYPE_REAL32)
    g.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
    g.conn.mav.param_request_read_send(1, 1, b"", 999)
    wait_until(lambda: h.call(lambda: len(h.swarm.vehicle(1).stats.rejected)) >= 3, 5, "counted")
    assert h.call(lambda: h.swarm.vehicle(1).ap.get_param("TKOFF_ALT")) == 50.0
    assert g.msg("HEARTBEAT").custom_mode == 15  # still GUIDED, still flying the same way
    still_serving(g, g)


def test_connect_and_disconnect_at_once(swarm_factory, gcs_factory) -> None:
    h = swarm_factory(2)
    other = gcs_factory(h.swarm.base_port)
    for _ in range(50):
        s = socket.create_connection(("127.0.0.1", h.swarm.base_port))
        s.close()
    for _ in range(10):  # reset by peer, mid-frame
        s = socket.create_connection(("127.0.0.1", h.swarm.base_port))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        s.sendall(frame(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))[:9])
        s.close()
    still_serving(other, other)
    g2 = gcs_factory(h.swarm.base_port + 10)  # the other vehicle too
    assert g2.target == 2
    wait_until(lambda: h.call(lambda: len(h.swarm.vehicle(1).clients)) == 1, 5, "clients gone")
