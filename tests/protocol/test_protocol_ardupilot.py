"""protocol.ardupilot: every number of the vocabulary is pymavlink's of the same name."""

from __future__ import annotations

from enum import IntEnum

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from protocol import ardupilot as ap

# Our enum -> the prefix of pymavlink's constants of the same names.
ENUMS: list[tuple[type[IntEnum], str]] = [
    (ap.PlaneMode, "PLANE_MODE_"),
    (ap.MavCmd, "MAV_CMD_"),
    (ap.MavResult, "MAV_RESULT_"),
    (ap.MavFrame, "MAV_FRAME_"),
    (ap.ParamType, "MAV_PARAM_TYPE_"),
    (ap.LandedState, "MAV_LANDED_STATE_"),
]

# Where ArduPilot's spelling differs from ours.
SPELLING = {"PLANE_MODE_INITIALISING": "PLANE_MODE_INITIALIZING", "PLANE_MODE_FBWA": "PLANE_MODE_FLY_BY_WIRE_A"}


@pytest.mark.parametrize(("enum", "prefix"), ENUMS, ids=[e.__name__ for e, _ in ENUMS])
def test_enum_values_are_pymavlinks(enum: type[IntEnum], prefix: str) -> None:
    for member in enum:
        name = SPELLING.get(prefix + member.name, prefix + member.name)
        assert int(member) == getattr(mav, name), name


def test_flags_and_constants_are_pymavlinks() -> None:
    assert ap.ModeFlag.SAFETY_ARMED == mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert ap.ModeFlag.CUSTOM_MODE_ENABLED == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert ap.MAV_TYPE_GCS == mav.MAV_TYPE_GCS
    assert ap.MAV_TYPE_ONBOARD_CONTROLLER == mav.MAV_TYPE_ONBOARD_CONTROLLER
    assert ap.MAV_AUTOPILOT_INVALID == mav.MAV_AUTOPILOT_INVALID
    assert ap.GPS_FIX_TYPE_3D == mav.GPS_FIX_TYPE_3D_FIX


def test_a_command_number_prints_as_the_number() -> None:
    # Logs and the daemon's summary key NACKs by the number ("400"), as pymavlink reports them.
    assert f"{ap.MavCmd.COMPONENT_ARM_DISARM}" == "400" and str(ap.MavResult.DENIED) == "2"
