"""Whether a dead daemon would leave a fly-away: the autopilot's parameters judged at start-up.

Nothing the daemon does survives SIGKILL, a crash of its computer or a cut cable; only the
autopilot's own GCS failsafe does. The daemon heartbeats as the GCS (from MAV_GCS_SYSID), so
when it stops ArduPlane's GCS failsafe takes over, if it is on: ``FS_GCS_ENABL`` 1 (or 2),
``FS_LONG_TIMEOUT`` s after the last heartbeat, ``FS_LONG_ACTN`` (Plane::check_long_failsafe,
Plane::failsafe_long_on_event). ArduPlane's defaults (FS_GCS_ENABL 0, FS_LONG_ACTN 0) leave it
off, and the aircraft flies its last GUIDED setpoint on: the demo's SIGKILL flew 2.1 -> 4.5 km
from home in 33 s. So before it takes control the daemon reads the parameters and
:func:`check` refuses to fly when the failsafe would not act, or when the autopilot's envelope
contradicts the mission's (ArduPlane refuses a GUIDED speed outside AIRSPEED_MIN..AIRSPEED_MAX,
and clips the roll at ROLL_LIMIT_DEG).

Pure: the values (as PARAM_VALUE carries them, floats; a name missing = not answered) and the
mission in, a :class:`Verdict` out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from onboard.mission import Mission
from protocol.ardupilot import GCS_FAILSAFE_PARAMS, FsGcsEnabl, FsLongActn

# ArduPlane 4.7's names (checked against the 4.7 SITL binary's parameter table): the envelope
# ones were ARSPD_FBW_MIN/_MAX and LIM_ROLL_CD (centidegrees) before 4.5, MAV_GCS_SYSID was
# SYSID_MYGCS before 4.7.
FAILSAFE_PARAMS = ("FS_GCS_ENABL", "FS_LONG_ACTN", "FS_LONG_TIMEOUT", "MAV_GCS_SYSID")
ENVELOPE_PARAMS = ("AIRSPEED_MIN", "AIRSPEED_MAX", "ROLL_LIMIT_DEG")
PREFLIGHT_PARAMS = FAILSAFE_PARAMS + ENVELOPE_PARAMS

# FS_LONG_TIMEOUT bounds, s of the autopilot's clock. Each second of it the aircraft of a dead
# daemon flies its last setpoint on: 20 s is at most 440 m at paper.toml's airspeed_max of
# 22 m/s (600 m at ArduPlane's AIRSPEED_MAX default of 30), a few formation circles from where
# the daemon died, where the demo's fly-away was kilometres. Below 2 s the daemon's 1 Hz
# heartbeat, one of them late on a busy link, would trip RTL in normal flight.
MAX_FS_TIMEOUT_S = 20.0
MIN_FS_TIMEOUT_S = 2.0

OVERRIDE_FLAG = "--allow-no-failsafe"


@dataclass(frozen=True)
class Verdict:
    """``refusal``: one line naming the parameter, its value and what to set (None: fly).

    ``warnings``: what the operator must hear but does not stop the flight (a refusal
    overridden by ``--allow-no-failsafe`` is one, prefixed ``UNSAFE:``). ``summary``: the
    failsafe as found, for the log.
    """

    refusal: str | None
    warnings: tuple[str, ...]
    summary: str

    @property
    def ok(self) -> bool:
        return self.refusal is None


def _whole(v: float | None) -> int | None:
    """An integer parameter's value, None if missing or not a whole number."""
    if v is None or not math.isfinite(v) or v != math.floor(v):
        return None
    return int(v)


def _fmt(v: float | None) -> str:
    return "not answered" if v is None else f"= {v:g}"


def _failsafe_findings(p: Mapping[str, float], gcs_sysid: int) -> tuple[list[str], list[str]]:
    """(refusals, warnings) about the GCS failsafe."""
    refuse: list[str] = []
    warn: list[str] = []
    fix = f"set FS_GCS_ENABL = 1, FS_LONG_ACTN = 1, FS_LONG_TIMEOUT = {GCS_FAILSAFE_PARAMS['FS_LONG_TIMEOUT']:g}"
    enabl_v = p.get("FS_GCS_ENABL")
    enabl = _whole(enabl_v)
    if enabl == FsGcsEnabl.OFF:
        refuse.append(f"FS_GCS_ENABL = 0 (GCS failsafe off): if vl-onboard dies the aircraft flies its last "
                      f"GUIDED setpoint on; {fix}")
    elif enabl == FsGcsEnabl.HB_AUTO:
        refuse.append("FS_GCS_ENABL = 3 acts only in AUTO, never in GUIDED: if vl-onboard dies the aircraft "
                      "flies its last setpoint on; set FS_GCS_ENABL = 1")
    elif enabl not in (FsGcsEnabl.HEARTBEAT, FsGcsEnabl.HB_RSSI):
        refuse.append(f"FS_GCS_ENABL {_fmt(enabl_v)}: not a GCS failsafe ArduPlane knows (0-3); {fix}")

    actn_v = p.get("FS_LONG_ACTN")
    actn = _whole(actn_v)
    if actn == FsLongActn.CONTINUE:
        refuse.append("FS_LONG_ACTN = 0 (continue): in GUIDED the failsafe does nothing and the aircraft flies "
                      "its last setpoint on; set FS_LONG_ACTN = 1 (RTL)")
    elif actn == FsLongActn.PARACHUTE:
        warn.append("FS_LONG_ACTN = 3 (parachute): without a parachute fitted and CHUTE_ENABLED = 1 the "
                    "failsafe does nothing in GUIDED; FS_LONG_ACTN = 1 (RTL) does not depend on one")
    elif actn == FsLongActn.GLIDE:
        warn.append("FS_LONG_ACTN = 2 (glide): if vl-onboard dies the aircraft glides down where it is")
    elif actn == FsLongActn.AUTO:
        warn.append("FS_LONG_ACTN = 4 (AUTO): if vl-onboard dies the aircraft flies the mission stored on it")
    elif actn not in (FsLongActn.RTL, FsLongActn.AUTOLAND):
        refuse.append(f"FS_LONG_ACTN {_fmt(actn_v)}: not a long-failsafe action ArduPlane knows (0-5); "
                      f"set FS_LONG_ACTN = 1 (RTL)")

    t = p.get("FS_LONG_TIMEOUT")
    if t is None or not math.isfinite(t):
        refuse.append(f"FS_LONG_TIMEOUT {_fmt(t)}: the GCS failsafe's delay is unknown; set FS_LONG_TIMEOUT = "
                      f"{GCS_FAILSAFE_PARAMS['FS_LONG_TIMEOUT']:g}")
    elif t > MAX_FS_TIMEOUT_S:
        refuse.append(f"FS_LONG_TIMEOUT = {t:g} s: a dead vl-onboard's aircraft would fly its last setpoint for "
                      f"{t:g} s before the failsafe acts; set FS_LONG_TIMEOUT <= {MAX_FS_TIMEOUT_S:g} (ArduPlane's "
                      f"default is 5)")
    elif t < MIN_FS_TIMEOUT_S:
        refuse.append(f"FS_LONG_TIMEOUT = {t:g} s: one late heartbeat of vl-onboard's 1 Hz would trip the "
                      f"failsafe; set FS_LONG_TIMEOUT >= {MIN_FS_TIMEOUT_S:g} (ArduPlane's default is 5)")

    gcs_v = p.get("MAV_GCS_SYSID")
    gcs = _whole(gcs_v)
    if gcs_v is None:
        warn.append(f"MAV_GCS_SYSID not answered (SYSID_MYGCS before ArduPlane 4.7): make sure it is {gcs_sysid}, "
                    f"vl-onboard's --gcs-sysid, or the GCS failsafe does not hear vl-onboard's heartbeats")
    elif gcs != gcs_sysid:
        refuse.append(f"MAV_GCS_SYSID {_fmt(gcs_v)} but vl-onboard heartbeats from {gcs_sysid}: the GCS failsafe "
                      f"does not hear it; set MAV_GCS_SYSID = {gcs_sysid} (or --gcs-sysid {gcs_v:g})")
    return refuse, warn


def _envelope_findings(p: Mapping[str, float], m: Mission) -> tuple[list[str], list[str]]:
    """(refusals, warnings): the autopilot's envelope must hold the mission's."""
    e = m.envelope
    refuse: list[str] = []
    warn: list[str] = []
    lo, hi, roll = p.get("AIRSPEED_MIN"), p.get("AIRSPEED_MAX"), p.get("ROLL_LIMIT_DEG")
    missing = [n for n, v in zip(ENVELOPE_PARAMS, (lo, hi, roll), strict=True) if v is None or not math.isfinite(v)]
    if missing:
        warn.append(f"{', '.join(missing)} not answered (ARSPD_FBW_MIN/_MAX, LIM_ROLL_CD before ArduPlane 4.5): "
                    f"the mission's envelope is not checked against the autopilot's")
    if lo is not None and math.isfinite(lo) and lo > e.airspeed_min:
        refuse.append(f"AIRSPEED_MIN = {lo:g} m/s is above the mission's envelope.airspeed_min = {e.airspeed_min:g}: "
                      f"ArduPlane refuses GUIDED speeds below it; set AIRSPEED_MIN <= {e.airspeed_min:g}")
    if hi is not None and math.isfinite(hi) and hi < e.airspeed_max:
        refuse.append(f"AIRSPEED_MAX = {hi:g} m/s is below the mission's envelope.airspeed_max = {e.airspeed_max:g}: "
                      f"ArduPlane refuses GUIDED speeds above it; set AIRSPEED_MAX >= {e.airspeed_max:g}")
    if roll is not None and math.isfinite(roll) and roll < e.max_bank_deg:
        refuse.append(f"ROLL_LIMIT_DEG = {roll:g} is below the mission's envelope.max_bank_deg = "
                      f"{e.max_bank_deg:g}: ArduPlane clips the roll the laws ask; set ROLL_LIMIT_DEG >= "
                      f"{e.max_bank_deg:g}")
    return refuse, warn


def _summary(p: Mapping[str, float], m: Mission, gcs_sysid: int) -> str:
    enabl, actn, t = _whole(p.get("FS_GCS_ENABL")), _whole(p.get("FS_LONG_ACTN")), p.get("FS_LONG_TIMEOUT")
    if enabl not in (FsGcsEnabl.HEARTBEAT, FsGcsEnabl.HB_RSSI) or t is None or not math.isfinite(t):
        return "GCS failsafe: none in GUIDED"
    try:
        action = FsLongActn(actn).name if actn is not None else "unknown"
    except ValueError:
        action = f"action {actn}"
    return (f"GCS failsafe: {action} {t:g} s after vl-onboard's last heartbeat (from sysid {gcs_sysid}); "
            f"until then at most {t * m.envelope.airspeed_max:.0f} m on the last setpoint at "
            f"{m.envelope.airspeed_max:g} m/s")


def check(params: Mapping[str, float], mission: Mission, gcs_sysid: int = 255,
          allow_no_failsafe: bool = False) -> Verdict:
    """Judge the autopilot's parameters before the daemon takes control.

    ``params``: name -> value as read (missing = not answered). ``gcs_sysid``: the source
    sysid of our heartbeats. ``allow_no_failsafe`` (the operator's ``--allow-no-failsafe``)
    turns the failsafe refusals into ``UNSAFE:`` warnings; an envelope contradiction is not a
    failsafe and is still refused.
    """
    fs_refuse, warnings = _failsafe_findings(params, gcs_sysid)
    env_refuse, env_warn = _envelope_findings(params, mission)
    warnings += env_warn
    refusals = env_refuse
    if allow_no_failsafe:
        warnings = [f"UNSAFE: {r} ({OVERRIDE_FLAG})" for r in fs_refuse] + warnings
    else:
        refusals = fs_refuse + refusals
        if fs_refuse:
            refusals[0] += f" (or {OVERRIDE_FLAG}, at your risk)"
    refusal = None
    if refusals:
        refusal = refusals[0]
        if len(refusals) > 1:
            others = ", ".join(r.split(" ", 1)[0] for r in refusals[1:])
            refusal += f"; also {others}"
    return Verdict(refusal, tuple(warnings), _summary(params, mission, gcs_sysid))
