"""The agent's interface to its autopilot: the state it reads and the actions it returns.

:class:`OwnState` is what the adapters make of the telemetry (onboard/adapters/telemetry.py, or
the simulator's stub); :class:`MavCommand` and :class:`AttitudeTarget` are what the core and the
take-off sequencer ask for, which the adapters put on the link (onboard/adapters/mavlink_link.py).
The numbers are protocol/ardupilot.py's. Pure: nothing here touches a link.
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.law.commands import GuidedCommand, Setpoint
from protocol.ardupilot import MavCmd, MavFrame


@dataclass(frozen=True, slots=True)
class OwnState:
    """The agent's own state from its autopilot's telemetry (ENU about the mission origin)."""

    t: float  # the autopilot's UNIX time, s
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    airspeed: float
    mode: int
    armed: bool
    position_valid: bool = True
    flying: bool = True
    # Optional, for the wind (onboard/law/wind.py); without either the core flies as in calm air.
    # heading: true heading of the airframe, rad clockwise from north (MAVLink ATTITUDE.yaw):
    #   with the airspeed it gives the air velocity, and ground minus air velocity the wind.
    # wind: the autopilot's own wind estimate, (east, north) m/s of where the air mass goes
    #   (ArduPilot's WIND message gives speed and the direction it blows FROM, deg:
    #   east = -speed·sin(dir), north = -speed·cos(dir); onboard.law.wind.wind_from_meteo);
    #   used instead of the heading when given.
    heading: float | None = None
    wind: tuple[float, float] | None = None
    roll: float | None = None  # rad, positive right wing down (ATTITUDE.roll): the turn efficiency


@dataclass(frozen=True, slots=True)
class MavCommand:
    """A MAVLink command to put on the autopilot link (COMMAND_INT when ``is_int``)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    is_int: bool = False
    frame: int = MavFrame.GLOBAL_INT


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET forcing the roll only (rad, positive right wing down).

    ArduPlane GUIDED flies a forced roll for 3 s after the last one, with TECS still on pitch
    and throttle (the GUIDED_CHANGE_SPEED/ALTITUDE setpoints), so it is sent every tick.
    """

    roll: float


Action = MavCommand | AttitudeTarget


def set_mode(mode: int) -> MavCommand:
    """DO_SET_MODE to an ArduPlane custom mode (:class:`protocol.ardupilot.PlaneMode`)."""
    return MavCommand(MavCmd.DO_SET_MODE, (1.0, float(mode), 0.0, 0.0, 0.0, 0.0, 0.0))



def guided_command(kind: Setpoint, cmd: GuidedCommand) -> MavCommand:
    """ArduPlane's GUIDED_CHANGE_* for one kind of setpoint (altitude AMSL, rate 0)."""
    if kind == Setpoint.AIRSPEED:
        return MavCommand(MavCmd.GUIDED_CHANGE_SPEED, (0.0, cmd.airspeed, 0.0, 0, 0, 0, 0))
    if kind == Setpoint.COURSE:
        kind_p1 = 1.0 if cmd.heading else 0.0  # 1 = the airframe's heading, 0 = course over ground
        return MavCommand(MavCmd.GUIDED_CHANGE_HEADING,
                          (kind_p1, cmd.course_deg % 360.0, cmd.lateral_accel, 0, 0, 0, 0))
    if kind == Setpoint.ALTITUDE:
        # docs/design.md: a nonzero rate only creeps on ArduPlane; 0 climbs at the TECS limit.
        return MavCommand(MavCmd.GUIDED_CHANGE_ALTITUDE, (0.0, 0.0, 0.0, 0, 0, 0, cmd.altitude),
                          is_int=True, frame=MavFrame.GLOBAL_INT)
    raise ValueError(f"no GUIDED command for setpoint {kind!r}")
