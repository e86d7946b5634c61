"""MAVLink 2 (ardupilotmega dialect) TCP servers for stub vehicles, on one simulated clock.

Vehicle ``i`` (0-based) listens on ``host:base_port + 10*i`` with sysid ``i + 1``
(ArduPilot SITL's convention), accepts any number of clients at once, and answers them as
ArduPlane would: streams (1 Hz by default, changed per link by REQUEST_DATA_STREAM or
SET_MESSAGE_INTERVAL, one-shot by REQUEST_MESSAGE), parameters, an empty mission, commands
with COMMAND_ACK, TIMESYNC. Garbage, bad CRCs, truncated frames and unknown message ids
are counted in :class:`LinkStats` and otherwise ignored.

Everything a vehicle *does* is in :class:`sitl.autopilot.Autopilot`; this module only
translates MAVLink to those calls and back, and drives the shared :class:`SimClock`.

From Python::

    swarm = Swarm(n=3, base_port=5760, speedup=5.0)
    await swarm.start()          # inside a running asyncio loop
    ...
    await swarm.stop()

or, from synchronous code (tests), ``handle = start_in_thread(Swarm(...))`` then
``handle.stop()``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from protocol.ardupilot import MavResult
from sitl.autopilot import PARAM_ALIASES, Autopilot, Telemetry
from sitl.faults import FaultPlan
from sitl.model import wind_components
from sitl.truth import TruthRecorder

log = logging.getLogger("vl-sitl")

COMP_AUTOPILOT = mav.MAV_COMP_ID_AUTOPILOT1
MSG_HEARTBEAT = mav.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mav.MAVLINK_MSG_ID_SYS_STATUS
MSG_SYSTEM_TIME = mav.MAVLINK_MSG_ID_SYSTEM_TIME
MSG_GPS_RAW_INT = mav.MAVLINK_MSG_ID_GPS_RAW_INT
MSG_ATTITUDE = mav.MAVLINK_MSG_ID_ATTITUDE
MSG_GLOBAL_POSITION_INT = mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_VFR_HUD = mav.MAVLINK_MSG_ID_VFR_HUD
MSG_HOME_POSITION = mav.MAVLINK_MSG_ID_HOME_POSITION
MSG_AUTOPILOT_VERSION = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_EXTENDED_SYS_STATE = mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE

# Streams every new link gets, at 1 Hz, as ArduPilot SITL's defaults do.
DEFAULT_STREAMS = (MSG_SYS_STATUS, MSG_GPS_RAW_INT, MSG_GLOBAL_POSITION_INT, MSG_ATTITUDE,
                   MSG_VFR_HUD, MSG_SYSTEM_TIME)
# REQUEST_DATA_STREAM groups, following ArduPilot's ap_message lists (the subset we have).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (MSG_SYS_STATUS, MSG_GPS_RAW_INT),
    mav.MAV_DATA_STREAM_POSITION: (MSG_GLOBAL_POSITION_INT,),
    mav.MAV_DATA_STREAM_EXTRA1: (MSG_ATTITUDE,),
    mav.MAV_DATA_STREAM_EXTRA2: (MSG_VFR_HUD,),
    mav.MAV_DATA_STREAM_EXTRA3: (MSG_SYSTEM_TIME,),
}
DATA_STREAMS[mav.MAV_DATA_STREAM_ALL] = tuple(m for g in DATA_STREAMS.values() for m in g)

# ArduPilot does not reply to a data-stream request for a group it has nothing in; nor do we.
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
FW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0  # 4.7.0-dev (FIRMWARE_VERSION_TYPE_DEV=0)
SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav.MAV_SYS_STATUS_SENSOR_GPS
           | mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | mav.MAV_SYS_STATUS_AHRS)
MAX_CLIENT_BUFFER = 512 * 1024  # bytes queued for a client that does not read: then drop


class SimClock:
    """Simulated time running ``speedup`` times faster than the wall clock (monotonic)."""

    def __init__(self, speedup: float = 1.0, start: float = 0.0,
                 wall: Callable[[], float] = time.monotonic) -> None:
        if not speedup > 0.0:
            raise ValueError("speedup must be > 0")
        self.speedup = speedup
        self._start = start
        self._wall = wall
        self._wall0 = wall()

    def now(self) -> float:
        """Simulated seconds."""
        return self._start + (self._wall() - self._wall0) * self.speedup


@dataclass
class LinkStats:
    """Counters of one vehicle's MAVLink side, over all its clients."""

    connections: int = 0
    received: int = 0
    sent: int = 0
    bad_data: int = 0  # garbage, bad CRC, truncated frames (pymavlink BAD_DATA)
    unknown_id: int = 0
    errors: int = 0  # exceptions while handling a message (logged, then ignored)
    dropped_slow: int = 0  # not sent because the client does not read
    rejected: dict[str, int] = field(default_factory=dict)
    # What the clients sent, by message type: handled, and lost to the fault plan (a cut link
    # or random loss). Tests read them to prove what a client did or did not send.
    received_by_type: dict[str, int] = field(default_factory=dict)
    dropped_in_by_type: dict[str, int] = field(default_factory=dict)
    commands: dict[int, int] = field(default_factory=dict)  # COMMAND_LONG/_INT by MAV_CMD
    # Commands and setpoints received with a NaN/inf parameter ("COMMAND_LONG 43000",
    # "SET_ATTITUDE_TARGET"): what a companion must never send, counted before anything acts on it.
    non_finite: dict[str, int] = field(default_factory=dict)


class Client:
    """One TCP client of one vehicle: its own parser/encoder, sequence and stream rates."""

    def __init__(self, vehicle: VehicleServer, writer: asyncio.StreamWriter, now: float) -> None:
        self.vehicle = vehicle
        self.writer = writer
        self.mav = mav.MAVLink(None, srcSystem=vehicle.sysid, srcComponent=COMP_AUTOPILOT)
        self.mav.robust_parsing = True
        self.intervals: dict[int, float] = {m: 1.0 for m in DEFAULT_STREAMS}
        self.intervals[MSG_HEARTBEAT] = 1.0
        # The first heartbeat comes ~1 s after connecting, as from ArduPilot SITL.
        self.next_due: dict[int, float] = {m: now + 1.0 for m in self.intervals}

    def set_interval(self, msgid: int, interval: float | None, now: float) -> None:
        """Stream ``msgid`` every ``interval`` simulated seconds; None stops it."""
        if interval is None:
            self.intervals.pop(msgid, None)
            self.next_due.pop(msgid, None)
        else:
            self.intervals[msgid] = interval
            self.next_due[msgid] = now


class VehicleServer:
    """MAVLink front-end of one :class:`Autopilot`."""

    def __init__(self, swarm: Swarm, ap: Autopilot, port: int) -> None:
        self.swarm = swarm
        self.ap = ap
        self.sysid = ap.sysid
        self.port = port
        self.clients: set[Client] = set()
        self.stats = LinkStats()
        self.server: asyncio.base_events.Server | None = None
        self._tm: Telemetry | None = None
        self._tm_t = -1.0
        self.lost = False
        self._home_announced = False
        # Its SYSTEM_TIME clock: offset (s) and rate from the swarm's common clock, as two
        # autopilots' clocks differ (an unsynchronised GPS, a SITL lagging under load).
        self.clock_offset_s = 0.0
        self.clock_rate = 1.0

    def unix_time_us(self, tm: Telemetry) -> int:
        """SYSTEM_TIME's time_unix_usec: the common clock, offset and scaled for this vehicle."""
        off = self.clock_offset_s + self.swarm.faults.clock_step(self.sysid, tm.time_s)
        return tm.time_unix_us + round((off + (self.clock_rate - 1.0) * tm.time_s) * 1e6)

    # ---------------------------------------------------------------- lifecycle
    async def start(self, host: str) -> None:
        """Listen on ``host:port``."""
        self.server = await asyncio.start_server(self._serve, host, self.port)

    async def close(self) -> None:
        """Stop listening and drop every client."""
        if self.server is not None:
            self.server.close()
            with contextlib.suppress(Exception):
                await self.server.wait_closed()
        for c in list(self.clients):
            c.writer.close()
        self.clients.clear()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.lost:
            writer.close()
            return
        now = self.swarm.now
        client = Client(self, writer, now)
        self.clients.add(client)
        self.stats.connections += 1
        try:
            while not self.lost:
                data = await reader.read(4096)
                if not data:
                    break
                self._feed(client, data)
        except (ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            # Shutting down. Returning (not re-raising) keeps asyncio's stream callback
            # from logging the cancellation as an error.
            pass
        finally:
            self.clients.discard(client)
            with contextlib.suppress(Exception):
                writer.close()

    # ---------------------------------------------------------------- receive
    def _feed(self, client: Client, data: bytes) -> None:
        try:
            msgs = client.mav.parse_buffer(data) or []
        except Exception:  # a parser bug must not take the vehicle down: resync
            log.warning("sysid %d: parser error, resetting", self.sysid, exc_info=True)
            self.stats.bad_data += 1
            client.mav = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=COMP_AUTOPILOT)
            client.mav.robust_parsing = True
            return
        now = self.swarm.now
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.stats.bad_data += 1
                continue
            if isinstance(m, mav.MAVLink_unknown) or t.startswith("UNKNOWN"):
                self.stats.unknown_id += 1
                continue
            if self.swarm.faults.drop(self.sysid, now):
                self.stats.dropped_in_by_type[t] = self.stats.dropped_in_by_type.get(t, 0) + 1
                continue
            self.stats.received += 1
            self.stats.received_by_type[t] = self.stats.received_by_type.get(t, 0) + 1
            try:
                self._handle(client, m, now)
            except Exception:
                self.stats.errors += 1
                log.warning("sysid %d: error handling %s", self.sysid, t, exc_info=True)

    def _reject(self, why: str) -> None:
        self.stats.rejected[why] = self.stats.rejected.get(why, 0) + 1
        log.info("sysid %d: rejected: %s", self.sysid, why)

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.sysid):
            return False
        return target_component is None or target_component in (0, COMP_AUTOPILOT)

    def _count_non_finite(self, what: str, values) -> None:
        if not all(math.isfinite(x) for x in values):
            self.stats.non_finite[what] = self.stats.non_finite.get(what, 0) + 1

    def _handle(self, client: Client, m, now: float) -> None:
        t = m.get_type()
        ap = self.ap
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            self._count_non_finite(f"{t} {m.command}", (m.param1, m.param2, m.param3, m.param4,
                                                        m.param5 if t == "COMMAND_LONG" else 0.0,
                                                        m.param6 if t == "COMMAND_LONG" else 0.0,
                                                        m.param7 if t == "COMMAND_LONG" else m.z))
        elif t == "SET_ATTITUDE_TARGET":
            self._count_non_finite(t, (*m.q, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust))
        elif t == "PARAM_SET":
            self._count_non_finite(t, (m.param_value,))
        if t == "HEARTBEAT":
            ap.gcs_heartbeat(m.get_srcSystem(), now)
        elif t in ("RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL"):
            # ArduPilot counts these as GCS heartbeats for the failsafe.
            ap.gcs_heartbeat(m.get_srcSystem(), now)
        elif t == "COMMAND_LONG":
            if self._for_us(m.target_system, m.target_component):
                p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
                self._command(client, m, m.command, p, False,
                              mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, now)
        elif t == "COMMAND_INT":
            if self._for_us(m.target_system, m.target_component):
                global_frame = m.frame in (0, 3, 5, 6, 10, 11)
                x = m.x / 1e7 if global_frame else float(m.x)
                y = m.y / 1e7 if global_frame else float(m.y)
                p = (m.param1, m.param2, m.param3, m.param4, x, y, m.z)
                self._command(client, m, m.command, p, True, m.frame, now)
        elif t == "SET_MODE":
            if m.target_system == self.sysid:
                if m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                    res = ap.set_mode(m.custom_mode, now)
                else:
                    res = MavResult.UNSUPPORTED
                self._ack(client, mav.MAV_CMD_DO_SET_MODE, res, m)
        elif t == "PARAM_REQUEST_LIST":
            if self._for_us(m.target_system):
                for i, name in enumerate(ap.param_names()):
                    self._send(client, self._param_msg(name, i))
        elif t == "PARAM_REQUEST_READ":
            if self._for_us(m.target_system):
                names = ap.param_names()
                asked = m.param_id if m.param_index < 0 else (
                    names[m.param_index] if m.param_index < len(names) else None)
                if asked is not None and ap.get_param(asked) is not None:
                    self._send(client, self._param_msg(asked))
                else:
                    self._reject(f"unknown parameter {m.param_id!r}/{m.param_index}")
        elif t == "PARAM_SET":
            if self._for_us(m.target_system):
                if ap.set_param(m.param_id, m.param_value):
                    msg = self._param_msg(m.param_id)
                    for c in list(self.clients):  # ArduPilot announces a change on every link
                        self._send(c, msg)
                else:
                    self._reject(f"PARAM_SET {m.param_id!r}={m.param_value}")
        elif t == "REQUEST_DATA_STREAM":
            if self._for_us(m.target_system):
                ids = DATA_STREAMS.get(m.req_stream_id, ())
                rate = m.req_message_rate
                for mid in ids:
                    if m.start_stop == 0 or rate == 0:
                        client.set_interval(mid, None, now)
                    else:
                        client.set_interval(mid, 1.0 / rate, now)
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                self._send(client, mav.MAVLink_timesync_message(int(now * 1e9), m.ts1))
        elif t == "SET_ATTITUDE_TARGET":
            if self._for_us(m.target_system, m.target_component):
                ap.set_attitude_target(int(m.type_mask), tuple(m.q))
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_us(m.target_system, m.target_component):
                ap.set_position_target_alt(m.alt, m.coordinate_frame)
        elif t.startswith("MISSION_"):
            self._mission(client, m, t)

    def _param_msg(self, name: str, index: int | None = None):
        names = self.ap.param_names()
        name = PARAM_ALIASES.get(name, name)
        idx = names.index(name) if index is None else index
        value = self.ap.get_param(name)
        if value is None:
            raise KeyError(f"no parameter {name}")
        return mav.MAVLink_param_value_message(
            name.encode(), float(value), self.ap.param_type(name),
            len(names), idx)

    def _ack(self, client: Client, command: int, result: int, m) -> None:
        self._send(client, mav.MAVLink_command_ack_message(
            command, int(result), 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _command(self, client: Client, m, command: int, p: tuple[float, ...],
                 is_int: bool, frame: int, now: float) -> None:
        """Commands about the link itself are answered here; the rest by the autopilot."""
        ap = self.ap
        self.stats.commands[command] = self.stats.commands.get(command, 0) + 1
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(client, p[0], p[1], now)
        elif command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            if math.isfinite(p[0]) and int(p[0]) in BUILDERS:
                iv = client.intervals.get(int(p[0]))
                us = -1 if iv is None else int(iv * 1e6)
                self._send(client, mav.MAVLink_message_interval_message(int(p[0]), us))
                res = MavResult.ACCEPTED
            else:
                res = MavResult.DENIED
        elif command == mav.MAV_CMD_REQUEST_MESSAGE:
            res = self._request_message(client, p[0])
        elif command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            res = self._request_message(client, MSG_AUTOPILOT_VERSION)
        elif command == mav.MAV_CMD_GET_HOME_POSITION:
            res = self._request_message(client, MSG_HOME_POSITION)
        else:
            res = ap.handle_command(command, p, is_int=is_int, frame=frame, now=now)
        if res != MavResult.ACCEPTED:
            self._reject(f"command {command} -> MAV_RESULT {int(res)}")
        self._ack(client, command, res, m)

    def _set_interval(self, client: Client, msgid: float, us: float, now: float) -> int:
        if not (math.isfinite(msgid) and math.isfinite(us)) or int(msgid) not in BUILDERS:
            return MavResult.DENIED
        mid = int(msgid)
        if us < 0:
            client.set_interval(mid, None, now)
        elif us == 0:
            default = 1.0 if mid in DEFAULT_STREAMS or mid == MSG_HEARTBEAT else None
            client.set_interval(mid, default, now)
        else:
            client.set_interval(mid, max(us / 1e6, 0.01), now)
        return MavResult.ACCEPTED

    def _request_message(self, client: Client, msgid: float) -> int:
        if not math.isfinite(msgid) or int(msgid) not in BUILDERS:
            return MavResult.DENIED
        msg = self.build(int(msgid))
        if msg is None:
            return MavResult.FAILED
        self._send(client, msg)
        return MavResult.ACCEPTED

    def _mission(self, client: Client, m, t: str) -> None:
        """Mission protocol, far enough for a GCS not to hang: the mission is empty
        (ArduPilot's item 0, home, only); uploads of more than that are refused cleanly."""
        if not self._for_us(getattr(m, "target_system", 0)):
            return
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        mtype = getattr(m, "mission_type", 0)
        if t == "MISSION_REQUEST_LIST":
            count = 1 if mtype == mav.MAV_MISSION_TYPE_MISSION else 0
            self._send(client, mav.MAVLink_mission_count_message(src, comp, count, mtype))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if mtype == mav.MAV_MISSION_TYPE_MISSION and m.seq == 0:
                tm = self.telemetry()
                self._send(client, mav.MAVLink_mission_item_int_message(
                    src, comp, 0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
                    0, 0, 0, 0, int(tm.home_lat * 1e7), int(tm.home_lon * 1e7),
                    tm.home_alt, mtype))
            else:
                self._send(client, mav.MAVLink_mission_ack_message(
                    src, comp, mav.MAV_MISSION_INVALID_SEQUENCE, mtype))
        elif t == "MISSION_COUNT":
            res = mav.MAV_MISSION_ACCEPTED if m.count == 0 else mav.MAV_MISSION_DENIED
            if m.count:
                self._reject(f"mission upload of {m.count} items")
            self._send(client, mav.MAVLink_mission_ack_message(src, comp, res, mtype))
        elif t == "MISSION_CLEAR_ALL":
            self._send(client, mav.MAVLink_mission_ack_message(
                src, comp, mav.MAV_MISSION_ACCEPTED, mtype))
        # MISSION_ACK, MISSION_ITEM(_INT) without a request, SET_CURRENT: ignored.

    # ---------------------------------------------------------------- send
    def _send(self, client: Client, msg) -> None:
        if self.lost or self.swarm.faults.drop(self.sysid, self.swarm.now):
            return
        tr = client.writer.transport
        if tr is None or tr.is_closing():
            return
        if tr.get_write_buffer_size() > MAX_CLIENT_BUFFER:
            self.stats.dropped_slow += 1
            return
        buf = msg.pack(client.mav)
        client.mav.seq = (client.mav.seq + 1) % 256
        tr.write(buf)
        self.stats.sent += 1

    def telemetry(self) -> Telemetry:
        """The autopilot's snapshot, computed once per simulated instant."""
        if self._tm is None or self._tm_t != self.ap.now:
            self._tm = self.ap.telemetry()
            self._tm_t = self.ap.now
        return self._tm

    def build(self, msgid: int):
        """The message ``msgid`` as of now, or None if it cannot be sent yet."""
        msg: Any = BUILDERS[msgid](self, self.telemetry())
        if msg is not None:
            for name, value in self.swarm.faults.bad_fields(self.sysid, msg.get_type(), self.ap.now):
                setattr(msg, name, value)
        return msg

    def service(self, now: float) -> None:
        """Send what is due on every client, and queued STATUSTEXTs."""
        ap = self.ap
        if ap.home_set and not self._home_announced:
            # ArduPilot sends HOME_POSITION on every link when home is (re)set.
            self._home_announced = True
            msg = self.build(MSG_HOME_POSITION)
            for c in list(self.clients):
                self._send(c, msg)
        while ap.statustext:
            sev, text = ap.statustext.popleft()
            msg = mav.MAVLink_statustext_message(sev, text.encode())
            for c in list(self.clients):
                self._send(c, msg)
        cache: dict[int, object] = {}
        for c in list(self.clients):
            for mid, due in list(c.next_due.items()):
                if now < due:
                    continue
                iv = c.intervals[mid]
                c.next_due[mid] = due + iv if due + iv > now - iv else now + iv
                if mid not in cache:
                    cache[mid] = self.build(mid)
                if cache[mid] is not None:
                    self._send(c, cache[mid])


# ------------------------------------------------------------------ message builders
def _b_heartbeat(v: VehicleServer, tm: Telemetry):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
    if tm.mode in (10, 11, 12, 13, 15):
        base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if tm.armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    if not tm.position_valid:
        status = mav.MAV_STATE_BOOT if tm.time_boot_ms < 2000 else mav.MAV_STATE_STANDBY
    elif tm.failsafe:
        status = mav.MAV_STATE_CRITICAL
    else:
        status = mav.MAV_STATE_ACTIVE if tm.armed else mav.MAV_STATE_STANDBY
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         base, tm.mode, status, 3)


def _b_sys_status(v: VehicleServer, tm: Telemetry):
    health = SENSORS if tm.position_valid else SENSORS & ~mav.MAV_SYS_STATUS_AHRS
    return mav.MAVLink_sys_status_message(SENSORS, SENSORS, health, 200, 12600, 500, 90,
                                          0, 0, 0, 0, 0, 0)


def _b_system_time(v: VehicleServer, tm: Telemetry):
    return mav.MAVLink_system_time_message(max(0, v.unix_time_us(tm)), tm.time_boot_ms)


def _deg7(x: float) -> int:
    return round(x * 1e7)


def _b_gps_raw(v: VehicleServer, tm: Telemetry):
    cog = round(math.degrees(math.atan2(tm.ve, tm.vn)) % 360.0 * 100) % 36000
    return mav.MAVLink_gps_raw_int_message(
        int(tm.time_s * 1e6), tm.fix_type, _deg7(tm.gps_lat), _deg7(tm.gps_lon),
        int(tm.gps_alt * 1000), 80, 120, int(tm.groundspeed * 100), cog, tm.satellites)


def _b_gpi(v: VehicleServer, tm: Telemetry):
    hdg = round(tm.heading_deg * 100) % 36000
    return mav.MAVLink_global_position_int_message(
        tm.time_boot_ms, _deg7(tm.lat), _deg7(tm.lon), int(tm.alt_amsl * 1000),
        int(tm.alt_rel * 1000), int(tm.vn * 100), int(tm.ve * 100), int(tm.vd * 100), hdg)


def _b_attitude(v: VehicleServer, tm: Telemetry):
    return mav.MAVLink_attitude_message(tm.time_boot_ms, tm.roll, tm.pitch, tm.yaw, 0.0, 0.0, 0.0)


def _b_vfr_hud(v: VehicleServer, tm: Telemetry):
    return mav.MAVLink_vfr_hud_message(tm.airspeed, tm.groundspeed, int(tm.heading_deg) % 360,
                                       tm.throttle, tm.alt_amsl, tm.climb)


def _b_home(v: VehicleServer, tm: Telemetry):
    if not tm.home_set:
        return None
    return mav.MAVLink_home_position_message(
        _deg7(tm.home_lat), _deg7(tm.home_lon), int(tm.home_alt * 1000), 0.0, 0.0, 0.0,
        (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(tm.time_s * 1e6))


def _b_version(v: VehicleServer, tm: Telemetry):
    return mav.MAVLink_autopilot_version_message(
        CAPABILITIES, FW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, v.sysid)


def _b_ext_state(v: VehicleServer, tm: Telemetry):
    landed = mav.MAV_LANDED_STATE_IN_AIR if tm.flying else mav.MAV_LANDED_STATE_ON_GROUND
    return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, landed)


BUILDERS: dict[int, Callable[[VehicleServer, Telemetry], object]] = {
    MSG_HEARTBEAT: _b_heartbeat,
    MSG_SYS_STATUS: _b_sys_status,
    MSG_SYSTEM_TIME: _b_system_time,
    MSG_GPS_RAW_INT: _b_gps_raw,
    MSG_GLOBAL_POSITION_INT: _b_gpi,
    MSG_ATTITUDE: _b_attitude,
    MSG_VFR_HUD: _b_vfr_hud,
    MSG_HOME_POSITION: _b_home,
    MSG_AUTOPILOT_VERSION: _b_version,
    MSG_EXTENDED_SYS_STATE: _b_ext_state,
}


# ------------------------------------------------------------------ the swarm
class Swarm:
    """N vehicles in one process, one simulated clock, one MAVLink server per vehicle.

    ``wind`` is (speed m/s, direction the wind blows *from*, deg); vehicles start on the
    ground ``spacing_m`` apart along east of ``home``, heading north. ``faults`` and
    ``truth`` may be given to inject faults and record the ground truth (10 Hz).
    ``ap_kwargs`` are passed to every :class:`Autopilot` (e.g. ``settle_s``, ``params``).
    ``clock_offsets``/``clock_rates`` (sysid -> s, sysid -> rate) make a vehicle's SYSTEM_TIME
    differ from the common clock: ``epoch + offset + rate * t``.
    """

    def __init__(self, n: int, *, base_port: int = 5760, host: str = "127.0.0.1",
                 speedup: float = 1.0, home: tuple[float, float, float] = (43.5632, 1.4805, 150.0),
                 wind: tuple[float, float] = (0.0, 0.0), gps_sigma: float = 0.0, seed: int = 0,
                 spacing_m: float = 30.0, faults: FaultPlan | None = None,
                 truth: TruthRecorder | None = None, unix_epoch: float | None = None,
                 clock_offsets: dict[int, float] | None = None,
                 clock_rates: dict[int, float] | None = None,
                 **ap_kwargs) -> None:
        if n < 1:
            raise ValueError("n must be >= 1")
        self.host = host
        self.base_port = base_port
        self.clock = SimClock(speedup)
        self.faults = faults or FaultPlan(seed=seed)
        self.truth = truth
        epoch = time.time() if unix_epoch is None else unix_epoch
        wn, we = wind_components(*wind)
        self.vehicles: list[VehicleServer] = []
        for i in range(n):
            ap = Autopilot(i + 1, home, offset_ne=(0.0, i * spacing_m), wind_ne=(wn, we),
                           gps_sigma=gps_sigma, seed=seed * 1000 + i, unix_epoch=epoch,
                           **ap_kwargs)
            self.vehicles.append(VehicleServer(self, ap, base_port + 10 * i))
        for what, table in (("clock offset", clock_offsets), ("clock rate", clock_rates)):
            for sysid, v in (table or {}).items():
                if not 1 <= sysid <= n:
                    raise ValueError(f"{what} for sysid {sysid}: vehicles are 1..{n}")
                if not math.isfinite(v) or (what == "clock rate" and v <= 0):
                    raise ValueError(f"{what} for sysid {sysid}: {v} is not a usable value")
        for sysid, off in (clock_offsets or {}).items():
            self.vehicles[sysid - 1].clock_offset_s = float(off)
        for sysid, rate in (clock_rates or {}).items():
            self.vehicles[sysid - 1].clock_rate = float(rate)
        self.now = 0.0
        self.ticks = 0
        self.max_tick_lag = 0.0  # largest wall delay of a tick beyond its period, s
        self._task: asyncio.Task | None = None
        self._stopping = False
        self.tick_wall = min(0.02, max(0.004, 0.05 / speedup))

    @property
    def autopilots(self) -> list[Autopilot]:
        """The vehicles' autopilots, index i = sysid i+1."""
        return [v.ap for v in self.vehicles]

    def vehicle(self, sysid: int) -> VehicleServer:
        """The server of ``sysid``."""
        return self.vehicles[sysid - 1]

    async def start(self) -> None:
        """Open every port and start the clock."""
        try:
            for v in self.vehicles:
                await v.start(self.host)
        except OSError:
            for v in self.vehicles:
                await v.close()
            raise
        self.clock = SimClock(self.clock.speedup)
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        """Stop the clock and close every port."""
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for v in self.vehicles:
            await v.close()

    async def wait(self) -> None:
        """Run until stopped."""
        if self._task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    def advance(self, target: float) -> None:
        """Step every vehicle to simulated time ``target`` (truth samples on 0.1 s ticks)."""
        while self.now < target - 1e-9:
            t = target
            if self.truth is not None and self.truth.next_t <= target:
                t = self.truth.next_t
            for v in self.vehicles:
                if not v.lost:
                    v.ap.gps_offset_ne = self.faults.gps_offset(v.sysid, t)
                    v.ap.gps_lost = self.faults.gps_lost(v.sysid, t)
                    v.ap.advance_to(t)
            self.now = max(self.now, t)
            if self.truth is not None and self.truth.next_t <= self.now + 1e-9:
                tt = round(self.truth.next_t, 6)
                for v in self.vehicles:
                    if not v.lost:
                        lat, lon, alt = v.ap.truth()
                        self.truth.record(tt, v.sysid, lat, lon, alt)
                self.truth.next_t = round(self.truth.next_t + self.truth.period, 6)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        next_wall = loop.time()
        while not self._stopping:
            self.advance(self.clock.now())
            for v in self.vehicles:
                if not v.lost and self.faults.killed(v.sysid, self.now):
                    v.lost = True
                    v.ap.crashed = True
                    log.warning("sysid %d lost at t=%.1f", v.sysid, self.now)
                    await v.close()
                if not v.lost:
                    v.service(self.now)
            self.ticks += 1
            next_wall += self.tick_wall
            delay = next_wall - loop.time()
            if delay < 0:
                self.max_tick_lag = max(self.max_tick_lag, -delay)
                next_wall = loop.time()
                delay = 0
            await asyncio.sleep(delay)


class SwarmThread:
    """A :class:`Swarm` running on its own event loop in a daemon thread (for tests and
    synchronous callers). ``call(fn)`` runs ``fn()`` on the loop thread and returns its
    result, so the swarm's state is only touched from its own thread."""

    def __init__(self, swarm: Swarm) -> None:
        self.swarm = swarm
        self.loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, name="vl-sitl", daemon=True)

    def _main(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self.swarm.start())
        except BaseException as e:  # report to the starting thread
            self._error = e
            self._started.set()
            return
        self._started.set()
        self.loop.run_until_complete(self.swarm.wait())
        self.loop.run_until_complete(self.swarm.stop())
        # Client reader tasks end once their sockets are closed; cancel what is left.
        pending = asyncio.all_tasks(self.loop)
        for t in pending:
            t.cancel()
        if pending:
            self.loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        self.loop.close()

    def start(self, timeout: float = 10.0) -> SwarmThread:
        """Start and wait until every port listens."""
        self.thread.start()
        if not self._started.wait(timeout):
            raise TimeoutError("swarm did not start")
        if self._error is not None:
            raise self._error
        return self

    def call(self, fn: Callable[[], object], timeout: float = 5.0):
        """Run ``fn()`` on the swarm's loop and return its result."""
        async def _c():
            return fn()
        return asyncio.run_coroutine_threadsafe(_c(), self.loop).result(timeout)

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the swarm and join the thread."""
        def _halt() -> None:
            self.swarm._stopping = True
            if self.swarm._task is not None:
                self.swarm._task.cancel()

        # The loop may already be closing (start failed, or stop called twice).
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(_halt)
        self.thread.join(timeout)


def start_in_thread(swarm: Swarm) -> SwarmThread:
    """Run ``swarm`` in a background thread; returns the handle (``.stop()`` it)."""
    return SwarmThread(swarm).start()
