"""onboard.agent.interface: each setpoint kind becomes its own GUIDED_CHANGE_* command."""

from __future__ import annotations

import pytest

from onboard.agent.interface import guided_command
from onboard.law.commands import GuidedCommand, Setpoint
from protocol.ardupilot import MavCmd, MavFrame

CMD = GuidedCommand(airspeed=16.0, course_deg=370.0, lateral_accel=5.0, altitude=210.0, heading=True)


def test_each_setpoint_has_its_command() -> None:
    speed = guided_command(Setpoint.AIRSPEED, CMD)
    course = guided_command(Setpoint.COURSE, CMD)
    alt = guided_command(Setpoint.ALTITUDE, CMD)
    assert (speed.command, speed.params[1], speed.is_int) == (MavCmd.GUIDED_CHANGE_SPEED, 16.0, False)
    assert (course.command, course.params[:3]) == (MavCmd.GUIDED_CHANGE_HEADING, (1.0, 10.0, 5.0))
    assert (alt.command, alt.params[6], alt.is_int, alt.frame) == (
        MavCmd.GUIDED_CHANGE_ALTITUDE, 210.0, True, MavFrame.GLOBAL_INT)


def test_an_unknown_kind_is_refused_not_flown_as_altitude() -> None:
    with pytest.raises(ValueError, match="setpoint"):
        guided_command("bank", CMD)  # type: ignore[arg-type]
