"""The MAVLink and ArduPilot vocabulary the daemon, the stub autopilot and the tests speak.

One home for every number of the autopilot's language: ArduPlane's custom modes, the MAV_CMD
numbers we send or serve, MAV_RESULT, MAV_FRAME, MAV_PARAM_TYPE and the few flags read from a
heartbeat. What ArduPlane does with them, and how that was measured, is in docs/design.md
("The aircraft interface: ArduPlane GUIDED").

The values are pymavlink's (the ``ardupilotmega`` dialect's ``PLANE_MODE_*``, ``MAV_CMD_*``,
``MAV_RESULT_*``... of the same names), written out rather than imported so that the pure core
and the stub aircraft need no MAVLink library: tests/protocol/test_protocol_ardupilot.py checks
every member against pymavlink's.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag


class PlaneMode(IntEnum):
    """ArduPlane's ``custom_mode`` numbers (HEARTBEAT.custom_mode, DO_SET_MODE param 2)."""

    MANUAL = 0
    CIRCLE = 1
    FBWA = 5
    AUTO = 10
    RTL = 11
    LOITER = 12
    TAKEOFF = 13
    GUIDED = 15
    INITIALISING = 16


class MavCmd(IntEnum):
    """The MAV_CMD numbers the daemon sends and the stub serves."""

    NAV_RETURN_TO_LAUNCH = 20
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    DO_CHANGE_SPEED = 178
    DO_SET_HOME = 179
    DO_REPOSITION = 192
    COMPONENT_ARM_DISARM = 400
    GUIDED_CHANGE_SPEED = 43000
    GUIDED_CHANGE_ALTITUDE = 43001
    GUIDED_CHANGE_HEADING = 43002


class MavResult(IntEnum):
    """COMMAND_ACK.result."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class MavFrame(IntEnum):
    """The MAV_FRAME values accepted for positions and altitudes."""

    GLOBAL = 0  # altitude AMSL
    GLOBAL_RELATIVE_ALT = 3  # altitude above home
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6


class ParamType(IntEnum):
    """MAV_PARAM_TYPE: how a parameter's value is stored (ArduPlane's TKOFF_ALT is INT16)."""

    UINT8 = 1
    INT8 = 2
    INT16 = 4
    INT32 = 6
    REAL32 = 9


class FsGcsEnabl(IntEnum):
    """ArduPlane's FS_GCS_ENABL (INT8; ArduPlane/defines.h ``gcs_failsafe``; default 0).

    Not MAVLink's (pymavlink has no such enum): ArduPlane's own. HB_RSSI fires on lost
    heartbeats as HEARTBEAT does, and also on a RADIO_STATUS remote RSSI gone silent; HB_AUTO
    fires only in AUTO, so never while the daemon flies GUIDED (Plane::check_long_failsafe).
    """

    OFF = 0
    HEARTBEAT = 1
    HB_RSSI = 2
    HB_AUTO = 3


class FsLongActn(IntEnum):
    """ArduPlane's FS_LONG_ACTN (INT8; ArduPlane/defines.h ``failsafe_action_long``; default 0).

    In GUIDED (Plane::failsafe_long_on_event): CONTINUE does nothing (the aircraft flies its
    last setpoint on), RTL and GLIDE change mode, PARACHUTE releases a parachute only where one
    is built in and enabled (else nothing), AUTO flies the stored mission, AUTOLAND (4.6+)
    lands or else RTLs.
    """

    CONTINUE = 0
    RTL = 1
    GLIDE = 2
    PARACHUTE = 3
    AUTO = 4
    AUTOLAND = 5


# The GCS failsafe as vlswarm asks it to be set on every aircraft: heartbeats from
# MAV_GCS_SYSID (the daemon's) missing for FS_LONG_TIMEOUT s (ArduPlane's default, 5) -> RTL.
# The daemon refuses to fly without it (onboard/agent/preflight.py); the demo, the tests and
# the benches set these, as an operator would in the aircraft's parameters.
GCS_FAILSAFE_PARAMS: dict[str, float] = {"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 1, "FS_LONG_TIMEOUT": 5.0}


class ModeFlag(IntFlag):
    """HEARTBEAT.base_mode bits read or set here (MAV_MODE_FLAG)."""

    CUSTOM_MODE_ENABLED = 1
    SAFETY_ARMED = 128


class LandedState(IntEnum):
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2


MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
GPS_FIX_TYPE_3D = 3
# ArduPilot's "force" value in param 2 of COMPONENT_ARM_DISARM (arming checks skipped).
FORCE_ARM_MAGIC = 21196.0
