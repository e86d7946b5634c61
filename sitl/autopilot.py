"""Pure ArduPlane-like autopilot on top of :mod:`sitl.model` (no IO, no wall clock).

Everything the MAVLink server (or the in-process lockstep simulator) does to a vehicle
goes through a handful of calls: :meth:`Autopilot.handle_command` (any ``MAV_CMD`` as
ArduPlane answers it, returning a ``MAV_RESULT``), :meth:`Autopilot.set_mode`,
:meth:`Autopilot.gcs_heartbeat`, the parameter calls, :meth:`Autopilot.step` /
:meth:`Autopilot.advance_to` with simulated time, and :meth:`Autopilot.telemetry`.

Behaviour follows what docs/design.md records from ArduPlane 4.7-dev SITL:

* modes by ``custom_mode`` number (:class:`protocol.ardupilot.PlaneMode`); re-selecting the current mode is a no-op
  (ArduPlane's ``set_mode`` returns early), any other mode change clears the GUIDED
  overrides;
* ``MAV_CMD_GUIDED_CHANGE_SPEED/_ALTITUDE/_HEADING`` with ArduPlane's ACKs: FAILED outside
  GUIDED, DENIED for a ground-speed type, a heading >= 360 or an altitude of 0, FAILED for
  an airspeed outside ``AIRSPEED_MIN..AIRSPEED_MAX``; each override holds until the next
  mode change (a heading hold flies straight on forever);
* ``MAV_CMD_DO_REPOSITION`` only as COMMAND_INT (UNSUPPORTED as COMMAND_LONG); outside
  GUIDED it needs ``param2`` bit 0 (change mode) or it FAILS; it flies to the point and
  circles it (``param3`` radius, ``param4`` nonzero = counter-clockwise);
* ``MAV_CMD_DO_CHANGE_SPEED`` sets the cruise airspeed, which a GUIDED_CHANGE_SPEED
  override masks while it is active;
* start-up as measured on ArduPlane SITL 4.7 (bench/arduplane_compare.py): ready 1.7 s after
  boot; lat/lon 0, then for half a second metres from (0, 0) (the estimator without an
  origin), then the position with a 3D fix at ``settle_s`` (9.5 s); HOME_POSITION a second
  later; arming refused ("Gyros inconsistent") until ``settle_s + arm_delay_s`` (23.1 s)
  unless forced;
* TAKEOFF mode + arm: 0.9 s later the ground roll (7.5 m/s²), lift-off at 16 m/s, a climb at
  full throttle (9.5 m/s, the airspeed up to 1.25 AIRSPEED_CRUISE) wings level below 10 m then
  towards a loiter point ``TKOFF_DIST`` (200 m) ahead; at ``TKOFF_ALT`` (an INT16: whole
  metres) the climb stops with ArduPlane's overshoot (about 10 m) and the aircraft circles that
  point at WP_LOITER_RAD and AIRSPEED_CRUISE;
* circles (LOITER, RTL, GUIDED points, after TAKEOFF) are flown by ArduPlane's L1 loiter law
  (AP_L1_Control::update_loiter, NAVL1_PERIOD 15 of plane.parm, damping 0.75): with the turn
  efficiency of the airframe the steady radius is 10-15 m more than asked (DO_REPOSITION
  radius 60: 75 m at 22 m/s, 69 m at 15 m/s, as ArduPlane);
* altitude (TECS): the demand filtered (2 s), then a 3.2 s loop within TECS_CLMB_MAX /
  TECS_SINK_MAX (5 m/s): +20 m takes 5.9 s to 63 %, 9.2 s to 90 %, as ArduPlane.

GCS failsafe, as in ArduPlane's ``Plane::check_long_failsafe`` and
``Plane::failsafe_long_on_event`` (ArduPlane/system.cpp and events.cpp):

* only HEARTBEATs (and RC_CHANNELS_OVERRIDE / MANUAL_CONTROL) whose *system id* is the
  GCS sysid parameter (``MAV_GCS_SYSID`` in 4.7, ``SYSID_MYGCS`` before; default 255)
  reset the timer; heartbeats from any other sysid (another vehicle, a companion that
  heartbeats with its own sysid) do not count;
* the timer starts when the autopilot is ready (1.7 s after boot: ArduPlane's init_ardupilot
  resets ``failsafe.last_heartbeat_ms``), so with ``FS_GCS_ENABL`` set and no GCS yet it fires
  on the ground ("GCS Failsafe On: RTL", seen on ArduPlane SITL: RTL, still RTL once the
  heartbeats arrive);
* ``FS_GCS_ENABL``: 0 off, 1 heartbeat, 2 heartbeat or RADIO_STATUS remote RSSI (the stub
  receives no RADIO_STATUS, so 2 acts as 1), 3 heartbeat but only in AUTO;
* the timeout is ``FS_LONG_TIMEOUT`` (s, default 5). ArduPlane has no ``FS_GCS_TIMEOUT``
  (that name is Copter/Rover's), so the stub has none either: code that sets it would be
  silently ignored by a real ArduPlane too;
* the action, ``FS_LONG_ACTN`` (0 continue, 1 RTL, 2 glide, 3 parachute): in GUIDED and
  AUTO only 1 (RTL) and 2 (FBWA glide) act -- with 0 ("continue") a GUIDED aircraft keeps
  its overrides and flies on; in MANUAL/FBWA/CIRCLE/LOITER anything but 2 or 3 means RTL;
  in TAKEOFF the same once the climb is over (ArduPlane's ``long_failsafe_pending``: the
  initial climb is left alone); RTL is left alone;
* when heartbeats resume the failsafe clears ("GCS Failsafe Off") but the mode is *not*
  restored.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from protocol.ardupilot import FORCE_ARM_MAGIC, MavCmd, MavFrame, MavResult, ModeFlag, ParamType, PlaneMode
from sitl.model import FixedWingModel, G, ModelParams

# The MAV_FRAME values accepted for altitudes.
_AMSL_FRAMES = {MavFrame.GLOBAL, MavFrame.GLOBAL_INT}
_REL_FRAMES = {MavFrame.GLOBAL_RELATIVE_ALT, MavFrame.GLOBAL_RELATIVE_ALT_INT}

# name -> (default, MAV_PARAM_TYPE, doc). A small but real table: the meanings are
# ArduPlane's (4.7 names where they changed).
PARAM_DEFAULTS: dict[str, tuple[float, int, str]] = {
    "MAV_SYSID": (1, ParamType.INT16, "this vehicle's MAVLink system id (applied at reboot)"),
    "MAV_GCS_SYSID": (255, ParamType.INT16, "sysid whose heartbeats feed the GCS failsafe"),
    "TKOFF_ALT": (50, ParamType.INT16, "TAKEOFF mode target altitude above home, whole m"),
    "WP_LOITER_RAD": (60, ParamType.INT16, "loiter radius, m; negative = counter-clockwise"),
    "RTL_RADIUS": (0, ParamType.INT16, "RTL loiter radius, m; 0 = WP_LOITER_RAD"),
    "RTL_ALTITUDE": (100.0, ParamType.REAL32, "RTL altitude above home, m; -1 = current"),
    "AIRSPEED_MIN": (10, ParamType.INT16, "minimum commanded airspeed, m/s"),
    "AIRSPEED_MAX": (30, ParamType.INT16, "maximum commanded airspeed, m/s"),
    "AIRSPEED_CRUISE": (22.0, ParamType.REAL32, "cruise airspeed, m/s"),
    "ROLL_LIMIT_DEG": (45.0, ParamType.REAL32, "maximum bank angle, deg"),
    "TECS_CLMB_MAX": (5.0, ParamType.REAL32, "maximum climb rate, m/s"),
    "TECS_SINK_MAX": (5.0, ParamType.REAL32, "maximum sink rate, m/s"),
    "NAVL1_PERIOD": (15.0, ParamType.REAL32, "L1 period, s (plane.parm's 15; ArduPlane's default 17)"),
    "FS_GCS_ENABL": (0, ParamType.INT8, "GCS failsafe: 0 off, 1 heartbeat, 2 RSSI, 3 heartbeat in AUTO"),
    "FS_LONG_TIMEOUT": (5.0, ParamType.REAL32, "long (and GCS) failsafe timeout, s"),
    "FS_LONG_ACTN": (0, ParamType.INT8, "long failsafe action: 0 continue, 1 RTL, 2 glide, 3 chute"),
    "FS_SHORT_ACTN": (0, ParamType.INT8, "short (RC only) failsafe action"),
    "ARMING_CHECK": (1, ParamType.INT32, "pre-arm checks; 0 skips the estimator wait"),
}
# Pre-4.7 names still answered, so that tools written for older firmware find them.
PARAM_ALIASES = {"SYSID_THISMAV": "MAV_SYSID", "SYSID_MYGCS": "MAV_GCS_SYSID"}

_TWO_PI = 2.0 * math.pi


def _wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


@dataclass(frozen=True)
class Telemetry:
    """Snapshot of what the vehicle reports (its estimate, with GPS noise and glitches).

    Angles in degrees except roll/pitch/yaw (radians, as in MAVLink ATTITUDE); velocities
    NED in m/s; altitudes in m.
    """

    time_s: float  # simulated seconds since the clock's zero
    time_boot_ms: int
    time_unix_us: int  # simulated UNIX time: the swarm's common clock
    lat: float  # deg; 0 until the estimator has settled
    lon: float
    alt_amsl: float  # m
    alt_rel: float  # m above home
    vn: float
    ve: float
    vd: float
    airspeed: float
    groundspeed: float
    heading_deg: float  # [0, 360)
    roll: float
    pitch: float
    yaw: float
    climb: float  # m/s, positive up
    throttle: int  # %
    mode: int  # custom_mode
    armed: bool
    fix_type: int  # GPS_FIX_TYPE: 0 no GPS, 1 no fix, 3 3D fix
    satellites: int
    position_valid: bool
    home_set: bool
    home_lat: float
    home_lon: float
    home_alt: float
    gps_lat: float  # raw GPS fix (valid once fix_type >= 3, before the estimator settles)
    gps_lon: float
    gps_alt: float
    failsafe: bool
    flying: bool


class Autopilot:
    """One ArduPlane-like vehicle: the model plus modes, commands, parameters, failsafe.

    ``boot_time`` is the simulated time (s) at which the vehicle booted; ``unix_epoch`` is
    the UNIX time (s) of simulated time 0, shared by every vehicle of a swarm so that
    SYSTEM_TIME is a common clock. ``settle_s`` is the estimator settle time after boot,
    ``arm_delay_s`` the extra time before the pre-arm checks pass. ``params`` overrides
    entries of :data:`PARAM_DEFAULTS`.
    """

    PHYSICS_DT = 0.02  # s, largest model step; advance_to() sub-steps to it
    READY_S = 1.7  # s from boot to "ArduPilot Ready": the GCS failsafe timer starts there
    HOME_DELAY_S = 1.0  # s from the position to HOME_POSITION
    NO_ORIGIN_S = 0.5  # s before the position when lat/lon are metres from (0, 0)
    TAKEOFF_DELAY_S = 0.9  # s from arming in TAKEOFF to the ground roll
    TAKEOFF_LVL_ALT = 10.0  # m: wings level below (ArduPlane TKOFF_LVL_ALT)
    TAKEOFF_DIST = 200.0  # m ahead of the start: the point TAKEOFF circles (TKOFF_DIST)
    TAKEOFF_SPEED_RATIO = 1.25  # full-throttle climb airspeed / AIRSPEED_CRUISE (27.5 seen)
    ALT_DEMAND_TAU = 2.0  # s, TECS's height demand filter
    ALT_TAU = 3.2  # s, the height loop
    L1_DAMPING = 0.75
    HEADING_TAU = 1.5  # s

    def __init__(
        self,
        sysid: int,
        home: tuple[float, float, float] = (43.5632, 1.4805, 150.0),
        *,
        heading_deg: float = 0.0,
        offset_ne: tuple[float, float] = (0.0, 0.0),
        wind_ne: tuple[float, float] = (0.0, 0.0),
        gps_sigma: float = 0.0,
        seed: int | None = None,
        boot_time: float = 0.0,
        unix_epoch: float = 1_700_000_000.0,
        settle_s: float = 9.5,
        arm_delay_s: float = 13.6,
        params: dict[str, float] | None = None,
        model: ModelParams | None = None,
    ) -> None:
        self.sysid = sysid
        self.boot_time = boot_time
        self.now = boot_time
        self.unix_epoch = unix_epoch
        self.settle_s = settle_s
        self.arm_delay_s = arm_delay_s
        self._param_type = {k: v[1] for k, v in PARAM_DEFAULTS.items()}
        self.params: dict[str, float] = {k: float(v[0]) for k, v in PARAM_DEFAULTS.items()}
        self.params["MAV_SYSID"] = float(sysid)
        for k, v in (params or {}).items():
            self.set_param(k, v)
        rng = np.random.default_rng(sysid if seed is None else seed)
        self.model = FixedWingModel(
            home_lat=home[0], home_lon=home[1], home_alt=home[2],
            params=model or ModelParams(), wind_north=wind_ne[0], wind_east=wind_ne[1],
            gps_sigma=gps_sigma, rng=rng, swing_seed=sysid if seed is None else seed,
        )
        st = self.model.state
        st.north, st.east = offset_ne
        st.heading = math.radians(heading_deg) % _TWO_PI
        self._apply_params()
        self.mode = PlaneMode.MANUAL
        self.armed = False
        self.crashed = False  # set by fault injection: the vehicle no longer exists
        self.home_set = False
        self.home = home
        self.gps_offset_ne = (0.0, 0.0)  # GPS glitch (m): moves the estimate, not the truth
        self.gps_lost = False  # GPS loss: no fix, the estimator dead-reckons
        self._gps_noise = (0.0, 0.0, 0.0)
        self._next_gps_epoch = boot_time
        self.statustext: deque[tuple[int, str]] = deque(maxlen=64)  # (MAV_SEVERITY, text)
        self.modes: deque[tuple[float, int]] = deque(maxlen=256)  # (time, mode) of each change: for tests
        # Navigation targets.
        self._target_ne = (st.north, st.east)
        self._target_alt = st.alt
        self._radius = 60.0
        self._ccw = False
        self._cruise = self.params["AIRSPEED_CRUISE"]
        self._takeoff_heading = st.heading
        self._takeoff_done = False
        self._takeoff_armed_at: float | None = None
        self._alt_dem = st.alt  # TECS's filtered height demand
        # GUIDED overrides (None = not active); cleared on a mode change.
        self._ov_speed: float | None = None
        self._ov_speed_accel = 0.0
        self._ov_speed_target: float | None = None
        self._ov_alt: float | None = None
        self._ov_alt_rate = 0.0
        self._ov_alt_demand = 0.0
        self._ov_heading: float | None = None  # rad
        self._ov_heading_is_cog = True
        self._ov_bank_max: float | None = None
        self._forced_roll = 0.0  # SET_ATTITUDE_TARGET; not cleared by a mode change, as in ArduPlane
        self._forced_roll_t = -math.inf
        # GCS failsafe: the timer starts at "ready", heartbeat or not.
        self._gcs_last_seen: float | None = boot_time + min(self.READY_S, settle_s)
        self.failsafe = False
        self.text(6, "ArduPlane V4.7.0-dev (vlswarm stub)")

    # ------------------------------------------------------------------ helpers
    def text(self, severity: int, msg: str) -> None:
        """Queue a STATUSTEXT (severity is MAV_SEVERITY: 4 warning, 6 info)."""
        self.statustext.append((severity, msg[:50]))

    def _since_boot(self, now: float | None = None) -> float:
        return (self.now if now is None else now) - self.boot_time

    def position_valid(self, now: float | None = None) -> bool:
        """True once the estimator has its origin (lat/lon reported)."""
        return self._since_boot(now) >= self.settle_s

    def _gps_fix(self) -> bool:
        return not self.gps_lost and self._since_boot() >= self.settle_s

    def _apply_params(self) -> None:
        """Push the parameters that shape the airframe's envelope into the model."""
        p = self.model.params
        p.airspeed_min = self.params["AIRSPEED_MIN"]
        p.airspeed_max = max(self.params["AIRSPEED_MAX"], p.airspeed_min)
        p.bank_max = math.radians(self.params["ROLL_LIMIT_DEG"])
        p.climb_max = self.params["TECS_CLMB_MAX"]
        p.sink_max = self.params["TECS_SINK_MAX"]

    # ------------------------------------------------------------------ parameters
    def param_names(self) -> list[str]:
        """Parameter names in index order."""
        return list(self.params)

    def param_type(self, name: str) -> int:
        """MAV_PARAM_TYPE of a parameter."""
        return self._param_type[PARAM_ALIASES.get(name, name)]

    def get_param(self, name: str) -> float | None:
        """Value of a parameter, None if there is no such parameter."""
        return self.params.get(PARAM_ALIASES.get(name, name))

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter; False (and no change) if unknown or not a finite number."""
        name = PARAM_ALIASES.get(name, name)
        if name not in self.params or not _finite(value):
            return False
        ptype = self._param_type[name]
        if ptype == ParamType.INT32:
            value = float(round(value))
        elif ptype != ParamType.REAL32:
            value = float(math.trunc(value))  # ArduPlane: TKOFF_ALT 60.7 reads back 60
        self.params[name] = float(value)
        if hasattr(self, "model"):
            self._apply_params()
            if name == "AIRSPEED_CRUISE":
                self._cruise = float(value)
        return True

    # ------------------------------------------------------------------ inputs
    def gcs_heartbeat(self, sysid: int, now: float) -> None:
        """A HEARTBEAT (or RC override / MANUAL_CONTROL) from ``sysid`` arrived at ``now``.

        Only the GCS sysid parameter counts, as in ArduPilot (``sysid_is_gcs``)."""
        if sysid != int(self.params["MAV_GCS_SYSID"]):
            return
        self._gcs_last_seen = now
        if self.failsafe:
            self.failsafe = False
            self.text(4, "GCS Failsafe Off")

    def set_mode(self, mode: int, now: float | None = None) -> int:
        """Change flight mode; returns a MAV_RESULT (FAILED for an unknown mode or one
        that needs a position before the estimator has settled)."""
        try:
            m = PlaneMode(int(mode))
        except (ValueError, TypeError, OverflowError):
            return MavResult.FAILED
        if m == PlaneMode.INITIALISING:
            return MavResult.FAILED
        if m == self.mode:
            return MavResult.ACCEPTED  # ArduPlane returns early: overrides persist
        needs_pos = m in (PlaneMode.AUTO, PlaneMode.RTL, PlaneMode.LOITER, PlaneMode.GUIDED, PlaneMode.TAKEOFF)
        if needs_pos and not self.position_valid(now):
            self.text(4, f"Mode change to {m.name} failed: requires position")
            return MavResult.FAILED
        self._enter(m)
        return MavResult.ACCEPTED

    def _clear_overrides(self) -> None:
        self._ov_speed = self._ov_speed_target = None
        self._ov_alt = None
        self._ov_heading = None
        self._ov_bank_max = None

    def _loiter_radius(self) -> tuple[float, bool]:
        r = self.params["WP_LOITER_RAD"]
        return max(abs(r), 5.0), r < 0

    def _enter(self, m: PlaneMode) -> None:
        st = self.model.state
        self._clear_overrides()
        self.mode = m
        here = (st.north, st.east)
        r, ccw = self._loiter_radius()
        if m in (PlaneMode.LOITER, PlaneMode.GUIDED):
            self._target_ne, self._target_alt = here, st.alt
            self._radius, self._ccw = r, ccw
        elif m == PlaneMode.CIRCLE:
            self._target_alt = st.alt
        elif m in (PlaneMode.RTL, PlaneMode.AUTO):
            # AUTO with the (always empty) mission completes at once and loiters at home.
            rr = self.params["RTL_RADIUS"]
            self._radius = max(abs(rr), 5.0) if rr else r
            self._ccw = rr < 0 if rr else ccw
            self._target_ne = self.model.local(self.home[0], self.home[1])
            ra = self.params["RTL_ALTITUDE"]
            self._target_alt = st.alt if ra < 0 else self.home[2] + ra
        elif m == PlaneMode.TAKEOFF:
            self._takeoff_heading = st.heading
            self._takeoff_done = False
            self._target_alt = self.home[2] + self.params["TKOFF_ALT"]
            d = self.TAKEOFF_DIST
            self._target_ne = (st.north + d * math.cos(st.heading), st.east + d * math.sin(st.heading))
            self._radius, self._ccw = r, ccw
            self._takeoff_armed_at = self.now if self.armed else None
        elif m in (PlaneMode.MANUAL, PlaneMode.FBWA):
            self._target_alt = st.alt
        self.text(6, f"Flight mode {m.name}")
        self.modes.append((self.now, int(m)))

    # ------------------------------------------------------------------ commands
    def handle_command(self, command: int, params: tuple[float, ...], *, is_int: bool,
                       frame: int, now: float) -> int:
        """Execute a ``MAV_CMD`` as ArduPlane does and return its ``MAV_RESULT``.

        ``params`` are the 7 parameters (for COMMAND_INT, p5/p6 already scaled to degrees
        and p7 in metres); ``is_int`` says whether it came as COMMAND_INT; ``frame`` is the
        COMMAND_INT frame (callers pass MAV_FRAME_GLOBAL_RELATIVE_ALT for COMMAND_LONG, as
        ArduPilot's own COMMAND_LONG -> COMMAND_INT conversion does)."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        try:
            handler = self._COMMANDS.get(int(command))
        except (TypeError, ValueError, OverflowError):
            return MavResult.UNSUPPORTED
        if handler is None or self.crashed:
            return MavResult.UNSUPPORTED
        return int(handler(self, p, is_int, frame, now))

    def _cmd_arm(self, p, is_int, frame, now) -> int:
        force = p[1] == FORCE_ARM_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return MavResult.ACCEPTED
            checks = self.params["ARMING_CHECK"] != 0
            if not force and self._since_boot(now) < self.settle_s + self.arm_delay_s and checks:
                self.text(3, "Arm: Gyros inconsistent")
                return MavResult.FAILED
            if not self.home_set:
                self._set_home_here()
            self.armed = True
            self._takeoff_armed_at = now
            self.text(6, "Arming motors")
            return MavResult.ACCEPTED
        if p[0] == 0.0:
            if not self.armed:
                return MavResult.ACCEPTED
            if not self.model.state.on_ground and not force:
                self.text(4, "Disarm refused: flying")
                return MavResult.FAILED
            self.armed = False
            self.text(6, "Disarming motors")
            return MavResult.ACCEPTED
        return MavResult.UNSUPPORTED

    def _cmd_set_mode(self, p, is_int, frame, now) -> int:
        if not _finite(p[0], p[1]):
            return MavResult.FAILED
        if not int(p[0]) & ModeFlag.CUSTOM_MODE_ENABLED:
            return MavResult.UNSUPPORTED
        return self.set_mode(int(p[1]), now)

    def _cmd_rtl(self, p, is_int, frame, now) -> int:
        return self.set_mode(PlaneMode.RTL, now)

    def _cmd_change_speed(self, p, is_int, frame, now) -> int:
        # p1 speed type (0 airspeed, 1 groundspeed), p2 speed (-1/-2: no change).
        if not _finite(p[0], p[1]):
            return MavResult.DENIED
        if p[1] < 0.0:
            return MavResult.ACCEPTED
        if int(p[0]) == 0:
            if not self.model.params.airspeed_min <= p[1] <= self.model.params.airspeed_max:
                return MavResult.FAILED
            self._cruise = p[1]  # masked by an active GUIDED_CHANGE_SPEED override
            return MavResult.ACCEPTED
        return MavResult.ACCEPTED  # ground-speed minimum: accepted, not modelled

    def _cmd_set_home(self, p, is_int, frame, now) -> int:
        if p[0] == 1.0:
            self._set_home_here()
            return MavResult.ACCEPTED
        if not _finite(p[4], p[5], p[6]) or not (-90 <= p[4] <= 90 and -180 <= p[5] <= 180):
            return MavResult.DENIED
        if p[4] == 0.0 and p[5] == 0.0:
            return MavResult.DENIED
        # The model's local frame stays about the boot point; only the reported home moves.
        self.home = (p[4], p[5], p[6])
        self.home_set = True
        return MavResult.ACCEPTED

    def _alt_from_frame(self, alt: float, frame: int) -> float | None:
        """AMSL altitude of ``alt`` given in ``frame``; None for an unsupported frame."""
        if frame in _AMSL_FRAMES:
            return alt
        if frame in _REL_FRAMES:
            return self.home[2] + alt
        return None

    def _cmd_reposition(self, p, is_int, frame, now) -> int:
        if not is_int:
            return MavResult.UNSUPPORTED
        if self.mode != PlaneMode.GUIDED and not (_finite(p[1]) and int(p[1]) & 1):
            return MavResult.FAILED
        lat, lon = p[4], p[5]
        if not _finite(lat, lon) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return MavResult.DENIED
        if lat == 0.0 and lon == 0.0:
            return MavResult.DENIED
        alt = None
        if _finite(p[6]):
            alt = self._alt_from_frame(p[6], frame)
            if alt is None:
                return MavResult.DENIED
        if self.mode != PlaneMode.GUIDED:
            res = self.set_mode(PlaneMode.GUIDED, now)
            if res != MavResult.ACCEPTED:
                return res
        self._target_ne = self.model.local(lat, lon)
        if alt is not None:
            self._target_alt = alt
            self._ov_alt = None
        r, ccw = self._loiter_radius()
        self._radius = abs(p[2]) if _finite(p[2]) and abs(p[2]) >= 5.0 else r
        self._ccw = bool(_finite(p[3]) and p[3] != 0.0) if _finite(p[3]) else ccw
        self._ov_heading = None  # flying to a point replaces a heading hold
        return MavResult.ACCEPTED

    def _cmd_guided_speed(self, p, is_int, frame, now) -> int:
        if self.mode != PlaneMode.GUIDED:
            return MavResult.FAILED
        if not _finite(p[0]) or int(p[0]) != 0:
            return MavResult.DENIED  # only airspeed (type 0) is supported by ArduPlane
        mp = self.model.params
        if not (_finite(p[1]) and mp.airspeed_min <= p[1] <= mp.airspeed_max):
            return MavResult.FAILED
        accel = p[2] if _finite(p[2]) and p[2] > 0.0 else 0.0
        self._ov_speed_target = p[1]
        self._ov_speed_accel = accel
        if self._ov_speed is None or accel == 0.0:
            self._ov_speed = p[1] if accel == 0.0 else self._current_speed_target()
        return MavResult.ACCEPTED

    def _cmd_guided_alt(self, p, is_int, frame, now) -> int:
        if self.mode != PlaneMode.GUIDED:
            return MavResult.FAILED
        if not _finite(p[6]) or p[6] == 0.0:
            return MavResult.DENIED
        alt = self._alt_from_frame(p[6], frame)
        if alt is None:
            return MavResult.DENIED
        self._ov_alt = alt
        self._ov_alt_rate = p[2] if _finite(p[2]) and p[2] > 0.0 else 0.0
        if self._ov_alt_rate > 0.0:
            # ArduPlane SITL: a nonzero rate only creeps; mimic it by slewing the demand
            # from the present altitude at a small fraction of the asked rate.
            self._ov_alt_demand = self.model.state.alt
        return MavResult.ACCEPTED

    def _cmd_guided_heading(self, p, is_int, frame, now) -> int:
        if self.mode != PlaneMode.GUIDED:
            return MavResult.FAILED
        if not _finite(p[0]):
            return MavResult.DENIED
        kind = int(p[0])
        if kind == 2:
            self._ov_heading = None
            self._ov_bank_max = None
            return MavResult.ACCEPTED
        if kind not in (0, 1):
            return MavResult.DENIED
        if not (_finite(p[1]) and 0.0 <= p[1] < 360.0):
            return MavResult.DENIED
        self._ov_heading = math.radians(p[1])
        self._ov_heading_is_cog = kind == 0
        if _finite(p[2]) and p[2] > 0.0:
            self._ov_bank_max = math.atan(p[2] / G)
        else:
            self._ov_bank_max = None
        return MavResult.ACCEPTED

    _COMMANDS: ClassVar[dict[int, Callable[..., int]]] = {
        MavCmd.COMPONENT_ARM_DISARM: _cmd_arm,
        MavCmd.DO_SET_MODE: _cmd_set_mode,
        MavCmd.NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        MavCmd.DO_CHANGE_SPEED: _cmd_change_speed,
        MavCmd.DO_SET_HOME: _cmd_set_home,
        MavCmd.DO_REPOSITION: _cmd_reposition,
        MavCmd.GUIDED_CHANGE_SPEED: _cmd_guided_speed,
        MavCmd.GUIDED_CHANGE_ALTITUDE: _cmd_guided_alt,
        MavCmd.GUIDED_CHANGE_HEADING: _cmd_guided_heading,
    }

    FORCED_TIMEOUT_S = 3.0  # ArduPlane's ModeGuided::update: a forced roll lasts 3 s

    def set_attitude_target(self, type_mask: int, q: tuple[float, ...]) -> bool:
        """SET_ATTITUDE_TARGET as ArduPlane reads it: only in GUIDED; the mask is read inverted,
        and the roll is forced when the attitude or the roll-rate bit is used. Pitch and
        throttle forcing are not modelled (TECS keeps them)."""
        if self.mode != PlaneMode.GUIDED or len(q) != 4 or not _finite(*q):
            return False
        used = (type_mask ^ 0xFF) & 0b10000111
        if not (used & 0b10000001):
            return False
        w, x, y, z = q
        self.force_roll(math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)))
        return True

    def force_roll(self, roll: float) -> None:
        """A forced roll (rad), flown in GUIDED for FORCED_TIMEOUT_S from now."""
        if self.mode == PlaneMode.GUIDED and math.isfinite(roll):
            self._forced_roll = roll
            self._forced_roll_t = self.now

    def set_position_target_alt(self, alt: float, frame: int) -> bool:
        """SET_POSITION_TARGET_GLOBAL_INT in plane GUIDED: only the altitude is used."""
        if self.mode != PlaneMode.GUIDED or not _finite(alt):
            return False
        a = self._alt_from_frame(alt, frame)
        if a is None:
            return False
        self._target_alt = a
        return True

    # ------------------------------------------------------------------ time
    def advance_to(self, now: float) -> None:
        """Advance simulated time to ``now`` (s), sub-stepping the physics."""
        while self.now < now - 1e-12:
            self.step(min(self.PHYSICS_DT, now - self.now))

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds: failsafe, guidance, then the airframe."""
        if dt <= 0.0 or self.crashed:
            self.now += max(dt, 0.0)
            return
        self.now += dt
        if not self.home_set and self._since_boot() >= self.settle_s + min(self.HOME_DELAY_S, self.settle_s):
            self._set_home_here()
        if not self.failsafe and self._gcs_last_seen is not None:  # else it cannot fire
            self._check_failsafe()
        self._guidance(dt)
        self.model.step(dt)
        if self.now >= self._next_gps_epoch:  # 10 Hz GPS: a new noise draw per fix
            self._gps_noise = self.model.gps_noise()
            self._next_gps_epoch = self.now + 0.1

    def _set_home_here(self) -> None:
        lat, lon, _ = self.model.geodetic()
        self.home = (lat, lon, self.model.state.alt if self.model.state.on_ground else self.home[2])
        self.home_set = True

    def _check_failsafe(self) -> None:
        enabl = int(self.params["FS_GCS_ENABL"])
        if self.failsafe or self._gcs_last_seen is None or enabl not in (1, 2, 3):
            return
        if enabl == 3 and self.mode != PlaneMode.AUTO:
            return
        if self.now - self._gcs_last_seen <= self.params["FS_LONG_TIMEOUT"]:
            return
        action = int(self.params["FS_LONG_ACTN"])
        if self.mode == PlaneMode.TAKEOFF and not self._takeoff_done and action not in (2, 3):
            return  # pending: checked again each step until the climb is over
        self.failsafe = True
        self.text(4, "GCS Failsafe On")
        if self.mode in (PlaneMode.GUIDED, PlaneMode.AUTO):
            if action == 1:
                self._enter(PlaneMode.RTL)
            elif action == 2:
                self._enter(PlaneMode.FBWA)
        elif self.mode in (PlaneMode.MANUAL, PlaneMode.FBWA, PlaneMode.CIRCLE, PlaneMode.LOITER, PlaneMode.TAKEOFF):
            if action == 2:
                if self.mode != PlaneMode.FBWA:
                    self._enter(PlaneMode.FBWA)
            elif action != 3:
                self._enter(PlaneMode.RTL)

    # ------------------------------------------------------------------ guidance
    def _current_speed_target(self) -> float:
        return self._ov_speed if self._ov_speed is not None else self._cruise

    def _turn_to(self, course_des: float, use_cog: bool, bank_max: float,
                 ff_rate: float = 0.0) -> float:
        """Bank command to turn onto ``course_des`` (rad): a first order of HEADING_TAU s once
        the airframe's turn efficiency is counted (ArduPlane's GUIDED heading hold: 1.1-1.8 s)."""
        st = self.model.state
        cur = self.model.course if use_cog else st.heading
        err = (course_des - cur + math.pi) % _TWO_PI - math.pi  # _wrap_pi
        rate = (ff_rate + err / self.HEADING_TAU) / max(self.model.params.turn_efficiency, 0.1)
        v = max(st.airspeed, 1.0)
        bank = math.atan(v * rate / G)
        return max(-bank_max, min(bank_max, bank))

    def _loiter_bank(self, bank_max: float) -> float:
        """Bank command onto the circle (target, radius, direction): ArduPlane's L1 loiter
        (AP_L1_Control::update_loiter), capture by the L1 law outside the circle, then a PD
        on the radial error plus the centripetal demand V²/d; the bank is atan(a/g)."""
        st = self.model.state
        period = max(self.params["NAVL1_PERIOD"], 1.0)
        zeta = self.L1_DAMPING
        omega = _TWO_PI / period
        kx, kv, k_l1 = omega * omega, 2.0 * zeta * omega, 4.0 * zeta * zeta
        cn, ce = self._target_ne
        an, ae = st.north - cn, st.east - ce  # centre -> aircraft
        d = math.hypot(an, ae)
        vn, ve, _ = self.model.ground_velocity
        gs = max(math.hypot(vn, ve), 1.0)
        if d > 0.1:
            un, ue = an / d, ae / d
        else:
            un, ue = vn / gs, ve / gs
        l1_dist = zeta * period * gs / math.pi
        xtrack_vel_cap = un * ve - ue * vn  # across the radial (positive: clockwise)
        ltrack_vel_cap = -(vn * un + ve * ue)  # along the radial, inbound
        nu = max(-math.pi / 2, min(math.pi / 2, math.atan2(xtrack_vel_cap, ltrack_vel_cap)))
        acc_cap = k_l1 * gs * gs / l1_dist * math.sin(nu)
        r = self._radius
        direction = -1.0 if self._ccw else 1.0
        xtrack_err = d - r
        acc_pd = xtrack_err * kx - ltrack_vel_cap * kv
        vel_tangent = xtrack_vel_cap * direction
        if ltrack_vel_cap < 0.0 and vel_tangent < 0.0:
            acc_pd = max(acc_pd, 0.0)  # flying the wrong way: never turn further out
        acc_ctr = vel_tangent * vel_tangent / max(0.5 * r, r + xtrack_err)
        acc_circ = direction * (acc_pd + acc_ctr)
        acc = acc_cap if xtrack_err > 0.0 and direction * acc_cap < direction * acc_circ else acc_circ
        return max(-bank_max, min(bank_max, math.atan(acc / G)))

    def _guidance(self, dt: float) -> None:
        model = self.model
        st, cmd = model.state, model.cmd
        bank_max = model.params.bank_max
        # Speed target, with the GUIDED_CHANGE_SPEED slew.
        ov_speed = self._ov_speed
        if ov_speed is not None and self._ov_speed_target is not None:
            if self._ov_speed_accel > 0.0:
                step = self._ov_speed_accel * dt
                d = self._ov_speed_target - ov_speed
                self._ov_speed = ov_speed = ov_speed + max(-step, min(step, d))
            else:
                self._ov_speed = ov_speed = self._ov_speed_target
        cmd.airspeed = ov_speed if ov_speed is not None else self._cruise
        cmd.takeoff = False
        alt_target = self._target_alt
        if not self.armed:
            cmd.throttle = False
            cmd.bank = 0.0
            cmd.climb_rate = 0.0
            return
        if st.on_ground:
            # Only TAKEOFF mode starts a take-off roll, a second after arming; elsewhere the
            # engine idles.
            t_arm = self._takeoff_armed_at
            cmd.throttle = (self.mode == PlaneMode.TAKEOFF and t_arm is not None
                            and self.now - t_arm >= self.TAKEOFF_DELAY_S)
            cmd.bank = 0.0
            cmd.climb_rate = self.model.params.takeoff_climb if cmd.throttle else 0.0
            cmd.takeoff = cmd.throttle
            cmd.airspeed = max(cmd.airspeed, self.model.params.airspeed_min)
            self._alt_dem = st.alt
            return
        cmd.throttle = True
        m = self.mode
        if m == PlaneMode.TAKEOFF:
            if not self._takeoff_done and st.alt >= alt_target:
                self._takeoff_done = True
                self._alt_dem = alt_target  # level off: TECS on TKOFF_ALT at once
            if not self._takeoff_done:
                # Full throttle and the take-off pitch: the climb is not TECS's.
                cmd.takeoff = True
                cmd.climb_rate = self.model.params.takeoff_climb
                cmd.airspeed = min(self.TAKEOFF_SPEED_RATIO * self._cruise, self.model.params.airspeed_max)
                self._alt_dem = st.alt
                if st.alt - self.home[2] < self.TAKEOFF_LVL_ALT:
                    cmd.bank = self._turn_to(self._takeoff_heading, False, math.radians(10.0))
                else:
                    cmd.bank = self._loiter_bank(bank_max)
                return
            cmd.bank = self._loiter_bank(bank_max)
        elif m in (PlaneMode.LOITER, PlaneMode.RTL, PlaneMode.AUTO):
            cmd.bank = self._loiter_bank(bank_max)
        elif m == PlaneMode.GUIDED:
            bmax = min(bank_max, self._ov_bank_max) if self._ov_bank_max else bank_max
            if self.now - self._forced_roll_t < self.FORCED_TIMEOUT_S:
                cmd.bank = max(-bank_max, min(bank_max, self._forced_roll))
            elif self._ov_heading is not None:
                cmd.bank = self._turn_to(self._ov_heading, self._ov_heading_is_cog, bmax)
            else:
                cmd.bank = self._loiter_bank(bmax)
            if self._ov_alt is not None:
                if self._ov_alt_rate > 0.0:
                    creep = 0.1 * self._ov_alt_rate * dt
                    d = self._ov_alt - self._ov_alt_demand
                    self._ov_alt_demand += max(-creep, min(creep, d))
                    alt_target = self._ov_alt_demand
                else:
                    alt_target = self._ov_alt
        elif m == PlaneMode.CIRCLE:
            cmd.bank = math.radians(15.0)
        else:  # MANUAL / FBWA without sticks: wings level
            cmd.bank = 0.0
        # Altitude as TECS: the demand filtered, then a proportional loop; the model clamps it
        # to the climb/sink limits and lags it.
        self._alt_dem += (alt_target - self._alt_dem) * (1.0 - math.exp(-dt / self.ALT_DEMAND_TAU))
        cmd.climb_rate = (self._alt_dem - st.alt) / self.ALT_TAU

    # ------------------------------------------------------------------ outputs
    def truth(self) -> tuple[float, float, float]:
        """True (lat deg, lon deg, alt m AMSL), without noise or glitch."""
        return self.model.geodetic()

    def estimate_local(self) -> tuple[float, float, float]:
        """The position estimate (north, east m from home; alt m AMSL): truth + glitch + noise.

        The in-process simulator reads it directly, saving a geodetic round trip per tick.
        """
        st = self.model.state
        dn, de, du = self._gps_noise
        gn, ge = self.gps_offset_ne
        return (st.north + dn + gn, st.east + de + ge, st.alt + du)

    def telemetry(self) -> Telemetry:
        """What the vehicle reports now (the estimate of :meth:`estimate_local`, geodetic)."""
        m, st = self.model, self.model.state
        since = max(self._since_boot(), 0.0)
        valid = self.position_valid()
        fix = self._gps_fix()
        glat, glon, galt = m.geodetic(*self.estimate_local())
        vn, ve, vu = m.ground_velocity
        lat, lon = (glat, glon) if valid else (0.0, 0.0)
        if not valid and fix is False and self.settle_s > self.NO_ORIGIN_S and not self.gps_lost \
                and since >= self.settle_s - self.NO_ORIGIN_S:
            # The estimator before its origin: metres from (0, 0) (ArduPlane: 1.05e-4 deg).
            dn, de, _ = self.estimate_local()
            lat, lon = (dn + 30.0) / 111_320.0, de / 111_320.0
        alt = galt if valid else 0.0
        return Telemetry(
            time_s=self.now,
            time_boot_ms=int(since * 1000.0),
            time_unix_us=int((self.unix_epoch + self.now) * 1e6),
            lat=lat, lon=lon, alt_amsl=alt,
            alt_rel=(alt - self.home[2]) if valid else 0.0,
            vn=vn, ve=ve, vd=-vu,
            airspeed=st.airspeed,
            groundspeed=math.hypot(vn, ve),
            heading_deg=math.degrees(st.heading) % 360.0,
            roll=st.bank, pitch=m.pitch, yaw=_wrap_pi(st.heading),
            climb=vu,
            throttle=(60 if self.model.cmd.throttle else 0) if self.armed else 0,
            mode=int(self.mode), armed=self.armed,
            fix_type=3 if fix else 1, satellites=12 if fix else 0,
            position_valid=valid, home_set=self.home_set,
            home_lat=self.home[0], home_lon=self.home[1], home_alt=self.home[2],
            gps_lat=glat if fix else 0.0, gps_lon=glon if fix else 0.0,
            gps_alt=galt if fix else 0.0,
            failsafe=self.failsafe, flying=not st.on_ground,
        )
