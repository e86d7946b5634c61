"""The autopilot's telemetry turned into the agent's own state, in the mission's local frame.

Pure: :class:`TelemetryFusion` is fed pymavlink message objects (anything with ``get_type()``
and MAVLink's field names) and wall times, and says when a new position arrived. It reads no
socket and no clock, so the tests feed it messages built by hand.

Time is the autopilot's: SYSTEM_TIME gives the offset between its UNIX time and its boot
time, and every GLOBAL_POSITION_INT carries ``time_boot_ms``. Under the SITL stub's speedup
that clock runs faster than the wall clock, and everything onboard (the phase manager's
dwell times, the peers' ages, the heartbeats that feed the autopilot's GCS failsafe) must
follow it, not the wall clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from onboard.core import OwnState
from onboard.mission import Origin
from onboard.wind import wind_from_meteo

GPS_FIX_3D = 3
NO_ORIGIN_DEG = 0.01  # |lat| and |lon| below this: the estimator's offsets from (0, 0), not a place
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8


@dataclass(frozen=True, slots=True)
class Position:
    """The last GLOBAL_POSITION_INT, in SI units."""

    time_boot_ms: int
    lat: float
    lon: float
    alt: float  # m AMSL
    vn: float
    ve: float
    vd: float
    heading_deg: float | None


class TelemetryFusion:
    """Keeps the autopilot's latest telemetry; :meth:`own_state` gives the core's OwnState.

    ``autopilot_sysid`` is learnt from the first autopilot heartbeat if None. Only messages
    from that system's autopilot component (1) are used: a GCS or another vehicle on the
    same link must not become "our" position.
    """

    def __init__(self, origin: Origin, autopilot_sysid: int | None = None) -> None:
        self.origin = origin
        self.sysid = autopilot_sysid
        self.mode: int | None = None
        self.armed = False
        self.heartbeat_wall: float | None = None
        self.position: Position | None = None
        self.position_wall: float | None = None
        self.fix_type: int | None = None
        self.airspeed: float | None = None
        self.yaw: float | None = None  # rad clockwise from north, ATTITUDE
        self.roll: float | None = None  # rad, right wing down positive, ATTITUDE
        self.wind: tuple[float, float] | None = None  # (east, north) m/s the air moves, ArduPilot's WIND
        self.landed_state: int | None = None
        self.alt_rel: float | None = None
        self.home_amsl: float | None = None  # m, HOME_POSITION.altitude
        self.unix_minus_boot: float | None = None  # s, from SYSTEM_TIME
        self.last_rx_wall: float | None = None
        self.received = 0
        self.ignored = 0

    # ------------------------------------------------------------------ input
    def feed(self, msg: Any, wall: float) -> bool:
        """Take one message; True if it was a new position (the loop's tick)."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return False
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            if msg.type in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER) or msg.autopilot == MAV_AUTOPILOT_INVALID:
                return False  # another GCS or companion, not an autopilot
            if self.sysid is None:
                self.sysid = src
        if self.sysid is None or src != self.sysid or comp != 1:
            self.ignored += 1
            return False
        self.received += 1
        self.last_rx_wall = wall
        if mtype == "HEARTBEAT":
            self.mode = int(msg.custom_mode)
            self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            self.heartbeat_wall = wall
        elif mtype == "GLOBAL_POSITION_INT":
            hdg = None if msg.hdg == 65535 else msg.hdg / 100.0
            self.position = Position(
                msg.time_boot_ms, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01, hdg,
            )
            self.alt_rel = msg.relative_alt * 1e-3
            self.position_wall = wall
            return True
        elif mtype == "SYSTEM_TIME":
            if msg.time_unix_usec > 0:
                self.unix_minus_boot = msg.time_unix_usec * 1e-6 - msg.time_boot_ms * 1e-3
        elif mtype == "GPS_RAW_INT":
            self.fix_type = int(msg.fix_type)
        elif mtype == "VFR_HUD":
            self.airspeed = float(msg.airspeed)
        elif mtype == "ATTITUDE":
            self.yaw = float(msg.yaw)
            self.roll = float(msg.roll)
        elif mtype == "WIND":  # ArduPilot's own estimate, direction the wind comes *from*
            self.wind = wind_from_meteo(float(msg.speed), float(msg.direction))
        elif mtype == "HOME_POSITION":
            self.home_amsl = msg.altitude * 1e-3
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        return False

    # ------------------------------------------------------------------ output
    @property
    def ready(self) -> bool:
        """A heartbeat, a position and the autopilot's clock have all been heard."""
        return self.mode is not None and self.position is not None and self.unix_minus_boot is not None

    def time(self) -> float:
        """The autopilot's UNIX time at the last position, s."""
        if self.position is None or self.unix_minus_boot is None:
            raise RuntimeError("no position or SYSTEM_TIME yet")
        return self.unix_minus_boot + self.position.time_boot_ms * 1e-3

    def position_valid(self) -> bool:
        """ArduPlane reports lat/lon about 0 until its estimator has an origin (metres from
        (0, 0): 2554e-7 deg was seen); a lost fix is invalid."""
        p = self.position
        if p is None or (abs(p.lat) < NO_ORIGIN_DEG and abs(p.lon) < NO_ORIGIN_DEG):
            return False
        return self.fix_type is None or self.fix_type >= GPS_FIX_3D

    def flying(self) -> bool:
        if self.landed_state is not None:
            return self.landed_state == MAV_LANDED_STATE_IN_AIR
        return (self.alt_rel or 0.0) > 5.0

    def own_state(self) -> OwnState:
        """The core's view of its own aircraft (ENU about the mission origin)."""
        p = self.position
        assert p is not None and self.mode is not None
        valid = self.position_valid()
        pos = self.origin.to_enu(p.lat, p.lon, p.alt) if valid else (0.0, 0.0, 0.0)
        speed = math.hypot(p.vn, p.ve)
        return OwnState(
            t=self.time(), pos=pos, vel=(p.ve, p.vn, -p.vd),
            airspeed=self.airspeed if self.airspeed is not None else speed,
            mode=self.mode, armed=self.armed, position_valid=valid, flying=self.flying(),
            heading=self.yaw, wind=self.wind, roll=self.roll,
        )
