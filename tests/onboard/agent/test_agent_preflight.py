"""The start-up verdict on the autopilot's parameters: would a dead daemon leave a fly-away?

Pure: parameter values (as PARAM_VALUE carries them) and paper.toml's mission (envelope
10..22 m/s, 45 deg of bank) in, the verdict out.
"""

from __future__ import annotations

import pytest
from support import PAPER

from onboard.agent.preflight import MAX_FS_TIMEOUT_S, MIN_FS_TIMEOUT_S, PREFLIGHT_PARAMS, check
from onboard.mission import load
from protocol.ardupilot import GCS_FAILSAFE_PARAMS

MISSION = load(PAPER)
# A well-set ArduPlane: the GCS failsafe as the README asks, plane.parm's envelope.
GOOD = {**GCS_FAILSAFE_PARAMS, "MAV_GCS_SYSID": 255.0, "AIRSPEED_MIN": 10.0, "AIRSPEED_MAX": 30.0,
        "ROLL_LIMIT_DEG": 65.0}
# ArduPlane's factory defaults (ArduPlane/Parameters.cpp): the failsafe off.
FACTORY = {**GOOD, "FS_GCS_ENABL": 0.0, "FS_LONG_ACTN": 0.0, "FS_LONG_TIMEOUT": 5.0}

# name: (changes to GOOD, words the refusal must contain; None = flies)
CASES: dict[str, tuple[dict[str, float | None], tuple[str, ...] | None]] = {
    "good": ({}, None),
    "factory defaults": (FACTORY, ("FS_GCS_ENABL = 0", "set FS_GCS_ENABL = 1", "--allow-no-failsafe",
                                   "also FS_LONG_ACTN")),
    "failsafe off": ({"FS_GCS_ENABL": 0.0}, ("FS_GCS_ENABL = 0", "set FS_GCS_ENABL = 1")),
    "heartbeat or RSSI": ({"FS_GCS_ENABL": 2.0}, None),  # fires on lost heartbeats as 1 does
    "only in AUTO": ({"FS_GCS_ENABL": 3.0}, ("FS_GCS_ENABL = 3", "never in GUIDED")),
    "unknown enable": ({"FS_GCS_ENABL": 7.0}, ("FS_GCS_ENABL = 7",)),
    "fractional enable": ({"FS_GCS_ENABL": 1.5}, ("FS_GCS_ENABL = 1.5",)),
    "enable not answered": ({"FS_GCS_ENABL": None}, ("FS_GCS_ENABL not answered",)),
    "continue": ({"FS_LONG_ACTN": 0.0}, ("FS_LONG_ACTN = 0", "continue", "FS_LONG_ACTN = 1")),
    "glide": ({"FS_LONG_ACTN": 2.0}, None),
    "parachute": ({"FS_LONG_ACTN": 3.0}, None),
    "autoland": ({"FS_LONG_ACTN": 5.0}, None),
    "unknown action": ({"FS_LONG_ACTN": 9.0}, ("FS_LONG_ACTN = 9",)),
    "action not answered": ({"FS_LONG_ACTN": None}, ("FS_LONG_ACTN not answered",)),
    "timeout at the bound": ({"FS_LONG_TIMEOUT": MAX_FS_TIMEOUT_S}, None),
    "timeout too long": ({"FS_LONG_TIMEOUT": 30.0}, ("FS_LONG_TIMEOUT = 30 s", "<= 20")),
    "timeout at the floor": ({"FS_LONG_TIMEOUT": MIN_FS_TIMEOUT_S}, None),
    "timeout too short": ({"FS_LONG_TIMEOUT": 1.0}, ("FS_LONG_TIMEOUT = 1 s", ">= 2")),
    "timeout not answered": ({"FS_LONG_TIMEOUT": None}, ("FS_LONG_TIMEOUT not answered",)),
    "timeout nan": ({"FS_LONG_TIMEOUT": float("nan")}, ("FS_LONG_TIMEOUT = nan",)),
    "another GCS sysid": ({"MAV_GCS_SYSID": 250.0}, ("MAV_GCS_SYSID = 250", "heartbeats from 255",
                                                      "--gcs-sysid 250")),
    "GCS sysid not answered": ({"MAV_GCS_SYSID": None}, None),  # older firmware: a warning
    "airspeed min above the mission's": ({"AIRSPEED_MIN": 12.0}, ("AIRSPEED_MIN = 12", "airspeed_min = 10")),
    "airspeed max below the mission's": ({"AIRSPEED_MAX": 20.0}, ("AIRSPEED_MAX = 20", "airspeed_max = 22")),
    "airspeed range equal to the mission's": ({"AIRSPEED_MIN": 10.0, "AIRSPEED_MAX": 22.0}, None),
    "roll limit below the mission's bank": ({"ROLL_LIMIT_DEG": 35.0}, ("ROLL_LIMIT_DEG = 35", "max_bank_deg = 45")),
    "envelope not answered": ({"AIRSPEED_MIN": None, "AIRSPEED_MAX": None, "ROLL_LIMIT_DEG": None}, None),
}


def params(changes: dict[str, float | None]) -> dict[str, float]:
    p: dict[str, float | None] = {**GOOD, **changes}
    return {k: v for k, v in p.items() if v is not None}


@pytest.mark.parametrize("case", list(CASES))
def test_verdict(case: str) -> None:
    changes, words = CASES[case]
    v = check(params(changes), MISSION, gcs_sysid=255)
    if words is None:
        assert v.ok and v.refusal is None, v.refusal
        return
    assert not v.ok and v.refusal is not None
    assert "\n" not in v.refusal
    for w in words:
        assert w in v.refusal, v.refusal


def test_every_parameter_read_is_judged() -> None:
    assert set(PREFLIGHT_PARAMS) == set(GOOD)
    assert check({}, MISSION).refusal is not None  # nothing answered: no failsafe known, no flight


@pytest.mark.parametrize("case", ["factory defaults", "only in AUTO", "continue", "timeout too long",
                                  "another GCS sysid"])
def test_the_override_turns_failsafe_refusals_into_loud_warnings(case: str) -> None:
    changes, _ = CASES[case]
    refused = check(params(changes), MISSION)
    v = check(params(changes), MISSION, allow_no_failsafe=True)
    assert v.ok
    unsafe = [w for w in v.warnings if w.startswith("UNSAFE: ")]
    assert unsafe and all("--allow-no-failsafe" in w for w in unsafe)
    assert refused.refusal is not None and refused.refusal.split(" ", 1)[0] in unsafe[0]
    # The first 32 bytes are what the peers' event carries: they must still say it.
    assert unsafe[0][:32].startswith("UNSAFE: FS_") or unsafe[0][:32].startswith("UNSAFE: MAV_")


def test_the_override_does_not_cover_an_envelope_contradiction() -> None:
    v = check(params({"FS_GCS_ENABL": 0.0, "AIRSPEED_MAX": 20.0}), MISSION, allow_no_failsafe=True)
    assert v.refusal is not None and v.refusal.startswith("AIRSPEED_MAX = 20")
    assert "--allow-no-failsafe" not in v.refusal


def test_warnings_for_what_cannot_be_checked_or_may_do_nothing() -> None:
    assert check(params({}), MISSION).warnings == ()
    assert any("MAV_GCS_SYSID not answered" in w for w in check(params({"MAV_GCS_SYSID": None}), MISSION).warnings)
    assert any("CHUTE_ENABLED" in w for w in check(params({"FS_LONG_ACTN": 3.0}), MISSION).warnings)
    env = check(params({"AIRSPEED_MIN": None, "ROLL_LIMIT_DEG": None}), MISSION).warnings
    assert any(w.startswith("AIRSPEED_MIN, ROLL_LIMIT_DEG not answered") for w in env), env


def test_the_summary_bounds_the_distance_flown_before_the_failsafe() -> None:
    # 5 s at paper.toml's airspeed_max of 22 m/s: 110 m on the last setpoint, then RTL.
    s = check(params({}), MISSION).summary
    assert "RTL 5 s after" in s and "at most 110 m" in s
    assert check(FACTORY, MISSION, allow_no_failsafe=True).summary == "GCS failsafe: none in GUIDED"
