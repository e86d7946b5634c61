"""The pure autopilot: ACKs, persistence, start-up, GCS failsafe, robustness to any input."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.ardupilot import MavCmd, MavResult, PlaneMode
from sitl.autopilot import Autopilot

REL = 3  # MAV_FRAME_GLOBAL_RELATIVE_ALT
ACC, DEN, UNS, FAIL = MavResult.ACCEPTED, MavResult.DENIED, MavResult.UNSUPPORTED, MavResult.FAILED


def cmd(ap: Autopilot, c: int, *p: float, is_int: bool = False, frame: int = REL) -> int:
    return ap.handle_command(c, tuple(p) + (0.0,) * (7 - len(p)), is_int=is_int, frame=frame,
                             now=ap.now)


def flying(mode: PlaneMode = PlaneMode.GUIDED, params: dict | None = None, **kw) -> Autopilot:
    """A vehicle at TKOFF_ALT (30 m), then switched to ``mode``."""
    ap = Autopilot(1, settle_s=5.0, arm_delay_s=5.0, params={"TKOFF_ALT": 30.0, **(params or {})}, **kw)
    ap.advance_to(10.5)
    assert ap.set_mode(PlaneMode.TAKEOFF, ap.now) == ACC
    assert cmd(ap, MavCmd.COMPONENT_ARM_DISARM, 1) == ACC
    ap.advance_to(ap.now + 30.0)
    assert ap.telemetry().alt_rel == pytest.approx(30.0, abs=2.0)
    assert ap.set_mode(mode, ap.now) == ACC
    return ap


def course(ap: Autopilot) -> float:
    tm = ap.telemetry()
    return math.degrees(math.atan2(tm.ve, tm.vn)) % 360.0


def test_startup_position_and_arming() -> None:
    # The defaults are ArduPlane SITL 4.7's start-up (bench/arduplane_compare.py): position and
    # 3D fix at 9.5 s, HOME_POSITION at 10.5 s, arming accepted from 23.1 s.
    ap = Autopilot(1)
    ap.advance_to(8.9)
    tm = ap.telemetry()
    assert (tm.lat, tm.lon, tm.position_valid, tm.fix_type) == (0.0, 0.0, False, 1)
    assert ap.set_mode(PlaneMode.GUIDED, ap.now) == FAIL
    ap.advance_to(9.2)  # the estimator without its origin: metres from (0, 0)
    tm = ap.telemetry()
    assert not tm.position_valid and 0.0 < abs(tm.lat) < 1e-3 and abs(tm.lon) < 1e-3
    ap.advance_to(9.6)
    tm = ap.telemetry()
    assert tm.position_valid and tm.fix_type == 3 and tm.lat == pytest.approx(43.5632, abs=1e-4)
    assert not tm.home_set
    ap.advance_to(10.6)
    assert ap.telemetry().home_set
    ap.advance_to(22.9)
    assert cmd(ap, MavCmd.COMPONENT_ARM_DISARM, 1) == FAIL  # pre-arm not yet passed ("Gyros inconsistent")
    ap.advance_to(23.2)
    assert cmd(ap, MavCmd.COMPONENT_ARM_DISARM, 1) == ACC
    assert ap.telemetry().armed
    assert cmd(ap, MavCmd.COMPONENT_ARM_DISARM, 7) == UNS


def test_takeoff_climbs_to_tkoff_alt_and_circles() -> None:
    ap = flying(PlaneMode.TAKEOFF)
    ap.advance_to(ap.now + 60.0)
    tm = ap.telemetry()
    assert tm.alt_rel == pytest.approx(30.0, abs=1.5)
    assert tm.mode == PlaneMode.TAKEOFF and abs(math.degrees(tm.roll)) > 10.0  # circling
    assert cmd(ap, MavCmd.COMPONENT_ARM_DISARM, 0) == FAIL  # no disarm in flight unless forced
    assert cmd(ap, MavCmd.COMPONENT_ARM_DISARM, 0, 21196) == ACC


def test_guided_acks_as_arduplane() -> None:
    ap = flying(PlaneMode.LOITER)
    for c, p in ((MavCmd.GUIDED_CHANGE_SPEED, (0, 25)), (MavCmd.GUIDED_CHANGE_ALTITUDE, (0, 0, 0, 0, 0, 0, 50)),
                 (MavCmd.GUIDED_CHANGE_HEADING, (0, 90, 5))):
        assert cmd(ap, c, *p) == FAIL  # outside GUIDED
    assert ap.set_mode(PlaneMode.GUIDED, ap.now) == ACC
    assert cmd(ap, MavCmd.GUIDED_CHANGE_SPEED, 1, 25) == DEN  # ground speed type
    assert cmd(ap, MavCmd.GUIDED_CHANGE_SPEED, 0, 35) == FAIL  # above AIRSPEED_MAX
    assert cmd(ap, MavCmd.GUIDED_CHANGE_SPEED, 0, 5) == FAIL  # below AIRSPEED_MIN
    assert cmd(ap, MavCmd.GUIDED_CHANGE_SPEED, 0, 25) == ACC
    assert cmd(ap, MavCmd.GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 0) == DEN  # altitude 0
    assert cmd(ap, MavCmd.GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 60, is_int=True, frame=REL) == ACC
    assert cmd(ap, MavCmd.GUIDED_CHANGE_HEADING, 0, 360, 5) == DEN
    assert cmd(ap, MavCmd.GUIDED_CHANGE_HEADING, 3, 90, 5) == DEN
    assert cmd(ap, MavCmd.GUIDED_CHANGE_HEADING, 0, 90, 5) == ACC
    assert cmd(ap, MavCmd.GUIDED_CHANGE_HEADING, 2) == ACC  # release
    assert cmd(ap, MavCmd.DO_REPOSITION, 0, 0, 0, 0, 43.57, 1.49, 50) == UNS  # DO_REPOSITION as COMMAND_LONG
    assert cmd(ap, MavCmd.DO_REPOSITION, 0, 0, 0, 0, 43.57, 1.49, 50, is_int=True) == ACC
    assert cmd(ap, 12345) == UNS


def test_overrides_persist_until_mode_change() -> None:
    ap = flying()
    assert cmd(ap, MavCmd.GUIDED_CHANGE_HEADING, 0, 90, 5) == ACC
    assert cmd(ap, MavCmd.GUIDED_CHANGE_SPEED, 0, 28) == ACC
    assert cmd(ap, MavCmd.DO_CHANGE_SPEED, 0, 15) == ACC  # DO_CHANGE_SPEED is masked by the override
    ap.advance_to(ap.now + 20.0)
    assert course(ap) == pytest.approx(90.0, abs=3.0)
    assert ap.telemetry().airspeed == pytest.approx(28.0, abs=1.0)
    ap.advance_to(ap.now + 120.0)  # a heading hold flies straight on forever
    assert course(ap) == pytest.approx(90.0, abs=1.0)
    assert ap.set_mode(PlaneMode.GUIDED, ap.now) == ACC  # same mode: nothing changes
    ap.advance_to(ap.now + 10.0)
    assert course(ap) == pytest.approx(90.0, abs=1.0)
    assert ap.set_mode(PlaneMode.LOITER, ap.now) == ACC
    assert ap.set_mode(PlaneMode.GUIDED, ap.now) == ACC  # overrides gone: circles, cruise 15
    ap.advance_to(ap.now + 30.0)
    assert ap.telemetry().airspeed == pytest.approx(15.0, abs=1.0)
    assert abs(math.degrees(ap.telemetry().roll)) > 10.0


def test_reposition_from_loiter_needs_change_mode_flag() -> None:
    ap = flying(PlaneMode.LOITER)
    lat, lon, _ = ap.model.geodetic(600.0, 0.0)
    assert cmd(ap, MavCmd.DO_REPOSITION, -1, 0, 0, 0, lat, lon, 40, is_int=True) == FAIL
    assert cmd(ap, MavCmd.DO_REPOSITION, -1, 1, 80, 0, lat, lon, 40, is_int=True) == ACC
    assert ap.mode == PlaneMode.GUIDED
    ap.advance_to(ap.now + 120.0)
    st_ = ap.model.state
    d = math.hypot(st_.north - 600.0, st_.east)
    # Circling the point at p3 = 80 m, outside it as ArduPlane's L1 loiter with the 0.715 turn
    # efficiency flies (60 asked at 22 m/s: 75 m on ArduPlane SITL, 75 m on the stub).
    assert d == pytest.approx(92.0, abs=5.0)
    assert ap.telemetry().alt_rel == pytest.approx(40.0, abs=2.0)


def test_gcs_failsafe_fires_on_the_ground_without_a_gcs() -> None:
    # ArduPlane SITL: FS_GCS_ENABL = 1 and no heartbeat yet -> "GCS Failsafe On: RTL" 5 s after
    # "ArduPilot Ready" (1.7 s), still RTL once the heartbeats arrive.
    ap = Autopilot(1, params={"FS_GCS_ENABL": 1})
    ap.advance_to(6.6)
    assert ap.mode == PlaneMode.MANUAL and not ap.failsafe
    ap.advance_to(6.8)
    assert ap.failsafe and ap.mode == PlaneMode.RTL
    ap.gcs_heartbeat(255, ap.now)
    ap.advance_to(8.0)
    assert not ap.failsafe and ap.mode == PlaneMode.RTL


def test_gcs_failsafe_only_gcs_sysid_counts() -> None:
    ap = flying()
    ap.gcs_heartbeat(255, ap.now)
    assert ap.set_param("FS_GCS_ENABL", 1) and ap.set_param("FS_LONG_ACTN", 1)
    for _ in range(20):  # the GCS heartbeating at 1 Hz: no failsafe
        ap.gcs_heartbeat(255, ap.now)
        ap.advance_to(ap.now + 1.0)
    assert ap.mode == PlaneMode.GUIDED and not ap.failsafe
    t_last = ap.now
    for _ in range(20):  # a companion heartbeating with its own sysid does not count
        ap.gcs_heartbeat(1, ap.now)
        ap.advance_to(ap.now + 1.0)
        if not ap.failsafe:
            assert ap.now - t_last <= 5.0 + 1.0
    assert ap.failsafe and ap.mode == PlaneMode.RTL
    ap.gcs_heartbeat(255, ap.now)
    assert not ap.failsafe and ap.mode == PlaneMode.RTL  # cleared, mode not restored


def test_gcs_failsafe_continue_keeps_guided() -> None:
    ap = flying(params={"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 0})
    ap.gcs_heartbeat(255, ap.now)
    ap.advance_to(ap.now + 6.0)
    assert ap.failsafe and ap.mode == PlaneMode.GUIDED  # "continue": ArduPlane flies on
    ap2 = flying(PlaneMode.LOITER, params={"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 0})
    ap2.gcs_heartbeat(255, ap2.now)
    ap2.advance_to(ap2.now + 6.0)
    assert ap2.mode == PlaneMode.RTL  # in LOITER "continue" still means RTL


def test_set_mode_rejects_unknown() -> None:
    ap = Autopilot(1, settle_s=0.0)
    assert ap.set_mode(99) == FAIL
    assert ap.set_mode(16) == FAIL
    assert cmd(ap, MavCmd.DO_SET_MODE, 0, 15) == UNS  # no custom-mode flag
    assert cmd(ap, MavCmd.DO_SET_MODE, 1, 15) == ACC


def test_parameters() -> None:
    ap = Autopilot(3)
    assert ap.get_param("MAV_SYSID") == 3 and ap.get_param("SYSID_THISMAV") == 3
    assert ap.set_param("AIRSPEED_MAX", 35)
    assert ap.model.params.airspeed_max == 35
    assert not ap.set_param("NOPE", 1)
    assert not ap.set_param("TKOFF_ALT", math.nan)
    assert ap.get_param("TKOFF_ALT") == 50.0


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.sampled_from([0.0, 1.0, 2.0, -1.0, 21196.0, 359.9, 360.0]))


@settings(max_examples=300, deadline=None)
@given(c=st.sampled_from([*MavCmd, 0, 65535]),
       p=st.tuples(*[finite_or_not] * 7), is_int=st.booleans(),
       frame=st.sampled_from([0, 3, 5, 6, 10, 99]))
def test_any_command_answers_and_keeps_flying(c, p, is_int, frame) -> None:
    ap = _GUIDED
    res = ap.handle_command(c, p, is_int=is_int, frame=frame, now=ap.now)
    assert res in set(MavResult)
    ap.advance_to(ap.now + 0.5)
    tm = ap.telemetry()
    assert all(math.isfinite(x) for x in (tm.lat, tm.lon, tm.alt_amsl, tm.airspeed, tm.roll))
    if ap.mode != PlaneMode.GUIDED or ap.model.state.on_ground:
        _reset()


def _reset() -> None:
    global _GUIDED
    _GUIDED = flying()


_GUIDED = flying()
