"""The autopilot's telemetry turned into the agent's own state, in the mission's local frame.

Pure: :class:`TelemetryFusion` is fed pymavlink message objects (anything with ``get_type()``
and MAVLink's field names) and wall times, and says when a new position arrived. It reads no
socket and no clock, so the tests feed it messages built by hand.

Time is the autopilot's: SYSTEM_TIME gives the offset between its UNIX time and its boot
time, and every GLOBAL_POSITION_INT carries ``time_boot_ms``. Under the SITL stub's speedup
that clock runs faster than the wall clock, and everything onboard (the phase manager's
dwell times, the peers' ages, the heartbeats that feed the autopilot's GCS failsafe) must
follow it, not the wall clock.

Nothing the autopilot says is trusted blindly (a NaN airspeed once became a NaN speed command,
an infinite one crashed the daemon). Each field is checked against what is physically
possible for the airframe of the mission's ``[envelope]``: finite, inside its MAVLink range and
not a sentinel (INT32_MAX, INT16_MAX), speeds below :data:`SPEED_FACTOR` times
``airspeed_max``, vertical speeds below that factor times ``max_climb``/``max_sink``,
altitudes within :data:`ALT_RANGE` of the origin, and a position no farther from the last one
than those speeds allow in the time between them. A refused field is counted in
:attr:`TelemetryFusion.rejected` under its name and the last good value stays; nothing
non-finite reaches :class:`~onboard.agent.interface.OwnState`.

A jump of the position or of the clock may also be true (an EKF reset, a GPS time fix, a
reboot of the autopilot): a new value is believed once a chain of samples has agreed with
it for :data:`CONFIRM_S` (position) or :data:`CLOCK_CONFIRM_S` (SYSTEM_TIME) of the
autopilot's time. Until then the old one is kept, so the time the fusion gives only moves
forward, in step with ``time_boot_ms``. A clock jump is counted (:attr:`clock_jumps`) and
reported once by :meth:`TelemetryFusion.take_clock_jump` when first seen, and a confirmed
re-base (:attr:`clock_rebases`) once by :meth:`TelemetryFusion.take_clock_rebase`.

Two times come out. :meth:`TelemetryFusion.time` is the autopilot's UNIX time, re-based: what
the peers judge our states' age by. :meth:`TelemetryFusion.steady_time` is the same without
its re-bases, advancing with ``time_boot_ms`` alone: what the daemon paces its loop, heartbeats
and status by, and what the core's timers run on (dwell times, command refreshes, take-off
retries), which a day's jump forward and back left a day in the future.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from onboard.agent.interface import OwnState
from onboard.law.wind import wind_from_meteo
from onboard.mission import Envelope, Origin
from protocol.ardupilot import (
    GPS_FIX_TYPE_3D,
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    LandedState,
    ModeFlag,
)

NO_ORIGIN_DEG = 0.01  # |lat| and |lon| below this: the estimator's offsets from (0, 0), not a place

SPEED_FACTOR = 3.0  # a speed beyond this many times the envelope's is a bad sample, not flight
MIN_VERTICAL_LIMIT = 15.0  # m/s: a dive or a gust may exceed max_sink; beyond this, impossible
JUMP_MARGIN = 30.0  # m added to the distance the speed limit allows (GPS noise, EKF corrections)
ALT_RANGE = (-1000.0, 10000.0)  # m about the origin: outside, not an aircraft of this mission
CONFIRM_S = 1.0  # s of agreeing samples before a jumped position (or a rebooted clock) is believed
HOLD_S = 1.0  # s: a velocity older than this is not held in place of a refused one
CLOCK_TOL = 2.0  # s a SYSTEM_TIME may disagree with the time_boot_ms progress
# s of agreeing SYSTEM_TIMEs before the clock is re-based: SYSTEM_TIME comes at 1 Hz, so a
# glitch of 4 s (5 samples at most, 4 s apart) is never believed.
CLOCK_CONFIRM_S = 5.0
CLOCK_SLEW = 0.05  # s the offset may move back per SYSTEM_TIME inside CLOCK_TOL
MAX_SPEEDUP = 100.0  # the autopilot's clock runs at most this fast against the wall (SITL)
REBOOT_BACK_MS = 2000  # time_boot_ms back by more than this: a reboot, not a reordered sample
MAX_UNIX = 4.2e9  # s, year 2103: beyond, SYSTEM_TIME is a sentinel, not a time
INT32_MAX = 2**31 - 1
INT16_MAX = 2**15 - 1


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
    valid: bool = True  # False: the fields are the last good ones, this sample's were refused


@dataclass(frozen=True, slots=True)
class _Sample:
    """One GLOBAL_POSITION_INT that passed the range checks, before the jump check."""

    boot_ms: int
    wall: float
    lat: float
    lon: float
    alt: float
    alt_rel: float


def _no_origin(s: _Sample) -> bool:
    return abs(s.lat) < NO_ORIGIN_DEG and abs(s.lon) < NO_ORIGIN_DEG


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class TelemetryFusion:
    """Keeps the autopilot's latest telemetry; :meth:`own_state` gives the core's OwnState.

    ``autopilot_sysid`` is learnt from the first autopilot heartbeat if None. Only messages
    from that system's autopilot component (1) are used: a GCS or another vehicle on the
    same link must not become "our" position.

    ``envelope`` (the mission's) bounds the plausible speeds; the defaults' if None.
    """

    def __init__(self, origin: Origin, autopilot_sysid: int | None = None, envelope: Envelope | None = None) -> None:
        self.origin = origin
        env = envelope or Envelope()
        self.max_speed = SPEED_FACTOR * env.airspeed_max
        self.max_vertical = max(SPEED_FACTOR * max(env.max_climb, env.max_sink), MIN_VERTICAL_LIMIT)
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
        self.rejected: dict[str, int] = {}  # field -> samples refused (see the module docstring)
        self.clock_jumps = 0  # SYSTEM_TIMEs that disagreed with time_boot_ms: runs of them, each one jump
        self.clock_rebases = 0  # of those, the ones that held for CLOCK_CONFIRM_S and were believed
        self.clock_stepped = 0.0  # s, the sum of the re-bases' steps: time() - steady_time()
        self.position_rebases = 0
        self._last: _Sample | None = None  # the last accepted position sample
        self._candidate: list[_Sample] = []  # samples agreeing with each other, not with _last
        self._vel_boot_ms: int | None = None  # time_boot_ms of the last good velocity
        self._clock_candidate: list[tuple[float, float]] = []  # (boot s, unix - boot) disagreeing
        self._rebase_step: float | None = None
        self._jump_step: float | None = None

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
            self.armed = bool(msg.base_mode & ModeFlag.SAFETY_ARMED)
            self.heartbeat_wall = wall
        elif mtype == "GLOBAL_POSITION_INT":
            return self._position(msg, wall)
        elif mtype == "SYSTEM_TIME":
            self._system_time(msg)
        elif mtype == "GPS_RAW_INT":
            self.fix_type = int(msg.fix_type)
        elif mtype == "VFR_HUD":
            v = float(msg.airspeed)
            if _finite(v) and 0.0 <= v <= self.max_speed:
                self.airspeed = v
            else:
                self._reject("airspeed")
        elif mtype == "ATTITUDE":
            yaw, roll = float(msg.yaw), float(msg.roll)
            if _finite(yaw) and abs(yaw) <= 2 * math.pi + 1e-3:
                self.yaw = yaw
            else:
                self._reject("yaw")
            if _finite(roll) and abs(roll) <= math.pi + 1e-3:
                self.roll = roll
            else:
                self._reject("roll")
        elif mtype == "WIND":  # ArduPilot's own estimate, direction the wind comes *from*
            speed, direction = float(msg.speed), float(msg.direction)
            if _finite(speed, direction) and 0.0 <= speed <= self.max_speed and abs(direction) <= 720.0:
                self.wind = wind_from_meteo(speed, direction)
            else:
                self._reject("wind")
        elif mtype == "HOME_POSITION":
            alt = msg.altitude * 1e-3  # int32 mm: INT32_MAX is 2147 km, outside ALT_RANGE
            if ALT_RANGE[0] <= alt - self.origin.alt <= ALT_RANGE[1]:
                self.home_amsl = alt
            else:
                self._reject("home")
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        return False

    def _reject(self, what: str) -> None:
        self.rejected[what] = self.rejected.get(what, 0) + 1

    def _position(self, msg: Any, wall: float) -> bool:
        """GLOBAL_POSITION_INT: checked, then believed; True if it is a tick."""
        boot_ms = int(msg.time_boot_ms)
        lat_e7, lon_e7, alt_mm, rel_mm = int(msg.lat), int(msg.lon), int(msg.alt), int(msg.relative_alt)
        last = self._last
        if last is not None and last.boot_ms - REBOOT_BACK_MS <= boot_ms <= last.boot_ms:
            self._reject("time_boot_ms")  # a duplicate or reordered sample: never a tick
            return False
        sane = (abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000
                and INT32_MAX not in (abs(lat_e7), abs(lon_e7), abs(alt_mm), abs(rel_mm)))
        alt, alt_rel = alt_mm * 1e-3, rel_mm * 1e-3
        # ArduPlane before its EKF origin: about (0, 0) and alt about 0 AMSL, not a place to check.
        no_origin = abs(lat_e7) < NO_ORIGIN_DEG * 1e7 and abs(lon_e7) < NO_ORIGIN_DEG * 1e7
        if sane and not no_origin and not (ALT_RANGE[0] <= alt - self.origin.alt <= ALT_RANGE[1]
                                           and ALT_RANGE[0] <= alt_rel <= ALT_RANGE[1]):
            sane = False
        if not sane:
            self._reject("position")
            return self._invalid_tick(boot_ms, wall)
        sample = _Sample(boot_ms, wall, lat_e7 * 1e-7, lon_e7 * 1e-7, alt, alt_rel)
        if last is not None and not self._consistent(last, sample):
            # Believe a jump only once samples have agreed with it for CONFIRM_S.
            if self._candidate and self._consistent(self._candidate[-1], sample):
                self._candidate.append(sample)
            else:
                self._candidate = [sample]
            if (self._candidate[-1].boot_ms - self._candidate[0].boot_ms) * 1e-3 < CONFIRM_S:
                self._reject("position_jump" if sample.boot_ms > last.boot_ms else "time_boot_ms")
                return self._invalid_tick(boot_ms, wall)
            self.position_rebases += 1
            if sample.boot_ms < last.boot_ms and self.unix_minus_boot is not None:
                # The autopilot rebooted: keep our time continuous until its SYSTEM_TIME says more.
                gap = max(sample.wall - last.wall, 0.0)
                self.unix_minus_boot += (last.boot_ms - sample.boot_ms) * 1e-3 + gap
        self._candidate = []
        self._last = sample
        vn, ve, vd, vel_ok = self._velocity(msg, boot_ms)
        # Without a believable velocity for HOLD_S the state is not one to steer by.
        self.position = Position(boot_ms, sample.lat, sample.lon, alt, vn, ve, vd, self._heading(msg), vel_ok)
        self.alt_rel = alt_rel
        self.position_wall = wall
        return True

    def _velocity(self, msg: Any, boot_ms: int) -> tuple[float, float, float, bool]:
        """(vn, ve, vd, usable): a refused velocity is replaced by the last good one for HOLD_S."""
        vn, ve, vd = msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01
        ok = (INT16_MAX not in (abs(msg.vx), abs(msg.vy), abs(msg.vz))
              and math.hypot(vn, ve) <= self.max_speed and abs(vd) <= self.max_vertical)
        if ok:
            self._vel_boot_ms = boot_ms
            return vn, ve, vd, True
        self._reject("velocity")
        p = self.position
        if p is not None and self._vel_boot_ms is not None and (boot_ms - self._vel_boot_ms) * 1e-3 <= HOLD_S:
            return p.vn, p.ve, p.vd, True
        return 0.0, 0.0, 0.0, False

    def _heading(self, msg: Any) -> float | None:
        if msg.hdg == 65535:
            return None
        if not 0 <= msg.hdg < 36000:
            self._reject("heading")
            return None
        return msg.hdg / 100.0

    def _consistent(self, a: _Sample, b: _Sample) -> bool:
        """Could the aircraft have flown from ``a`` to ``b``, and its clock run from one to the other?"""
        dt = (b.boot_ms - a.boot_ms) * 1e-3
        if dt <= 0 or dt > MAX_SPEEDUP * max(b.wall - a.wall, 0.0) + CLOCK_TOL:
            return False
        if _no_origin(a) or _no_origin(b):
            return True  # no origin yet (ArduPlane's about 0/0): nothing to compare
        e, n, u = self.origin.to_enu(b.lat, b.lon, b.alt)
        e0, n0, u0 = self.origin.to_enu(a.lat, a.lon, a.alt)
        if math.hypot(e - e0, n - n0) > self.max_speed * dt + JUMP_MARGIN:
            return False
        # ArduPlane SITL at boot: lat/lon already home, alt and relative_alt still 0 for ~0.1 s.
        no_alt = any(abs(x.alt) < 1.0 and abs(x.alt_rel) < 1.0 for x in (a, b))
        return no_alt or abs(u - u0) <= self.max_vertical * dt + JUMP_MARGIN

    def _invalid_tick(self, boot_ms: int, wall: float) -> bool:
        """A refused position: no tick, unless none has been believed for HOLD_S.

        One bad sample is skipped (the next comes in 0.1 s); a run of them must not leave the
        loop silent while the aircraft flies on its last setpoint, so after HOLD_S each one is
        a tick with the position invalid, which the daemon answers with LOITER.
        """
        last, p = self._last, self.position
        if last is None or p is None or not 0 < (boot_ms - last.boot_ms) * 1e-3 - HOLD_S < 3600.0:
            return False
        if boot_ms <= p.time_boot_ms:
            return False
        self.position = Position(boot_ms, p.lat, p.lon, p.alt, 0.0, 0.0, 0.0, None, valid=False)
        self.position_wall = wall
        return True

    def _system_time(self, msg: Any) -> None:
        """SYSTEM_TIME: the autopilot's UNIX time, believed when it agrees with time_boot_ms."""
        if msg.time_unix_usec <= 0:
            return  # no GPS time yet
        unix, boot = msg.time_unix_usec * 1e-6, msg.time_boot_ms * 1e-3
        if not unix <= MAX_UNIX:
            self._reject("system_time")
            return
        offset = unix - boot
        if self.unix_minus_boot is None:
            self.unix_minus_boot = offset
            return
        if abs(offset - self.unix_minus_boot) <= CLOCK_TOL:
            # Follow the autopilot: forward at once (peers judge our states' age by this clock),
            # back by at most CLOCK_SLEW per message, less than the 0.1 s between two positions,
            # so that the time never goes back.
            self.unix_minus_boot += max(offset - self.unix_minus_boot, -CLOCK_SLEW)
            self._clock_candidate = []
            return
        self._reject("system_time")
        c = self._clock_candidate
        if c and (abs(offset - c[0][1]) > CLOCK_TOL or boot <= c[-1][0]):
            c.clear()
        if not c:
            self.clock_jumps += 1
            self._jump_step = offset - self.unix_minus_boot
        c.append((boot, offset))
        if c[-1][0] - c[0][0] >= CLOCK_CONFIRM_S:
            step = offset - self.unix_minus_boot
            self._rebase_step = (self._rebase_step or 0.0) + step
            self.clock_stepped += step
            self.unix_minus_boot = offset
            self.clock_rebases += 1
            c.clear()

    def take_clock_jump(self) -> float | None:
        """The step (s) of the last clock jump seen since the last call, or None; reported once.

        Seen, not believed: the time stays on the old clock until the jump has held."""
        step, self._jump_step = self._jump_step, None
        return step

    def take_clock_rebase(self) -> float | None:
        """The step (s) of the clock re-based since the last call, or None; reported once.

        After a backward step the daemon must not compare new times with ones it kept.
        """
        step, self._rebase_step = self._rebase_step, None
        return step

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

    def steady_time(self) -> float:
        """:meth:`time` less every re-base of the autopilot's clock, s: it never jumps."""
        return self.time() - self.clock_stepped

    def position_valid(self) -> bool:
        """ArduPlane reports lat/lon about 0 until its estimator has an origin (metres from
        (0, 0): 2554e-7 deg was seen); a lost fix is invalid."""
        p = self.position
        if p is None or not p.valid or (abs(p.lat) < NO_ORIGIN_DEG and abs(p.lon) < NO_ORIGIN_DEG):
            return False
        return self.fix_type is None or self.fix_type >= GPS_FIX_TYPE_3D

    def flying(self) -> bool:
        if self.landed_state is not None:
            return self.landed_state == LandedState.IN_AIR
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
