"""The mission file: one TOML document describing the team, the circle, the route and the gains.

Loaded into frozen dataclasses; every refusal names the offending key and value, so an operator
learns what to fix before anything flies. Positions are metres east/north of the mission's
origin (the local ENU frame every agent shares), or latitude/longitude in degrees.
"""

from __future__ import annotations

import logging
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

import pymap3d

from protocol.errors import KeyspaceError, VlswarmError
from protocol.keyspace import SWARM_RULE, check_swarm

G = 9.80665  # m/s², standard gravity; the stub aircraft (sitl/model.py) flies with this one too
log = logging.getLogger("vlswarm.mission")

# Bounds of a mission that makes physical sense for a small fixed-wing team; a value outside
# is a typo or a unit error (degrees for radians, km for m, a lat/lon of 0), refused by name.
MAX_RANGE_M = 50_000.0  # WP0, the waypoints and the circle's centre within this of the origin
MAX_AREA_M = 50_000.0  # ... and within this of each other (the waiting circle's edge counts)
MIN_BASE_ALT = 10.0  # m above the origin: below, the lowest layer is in the trees
MAX_TOP_ALT = 5_000.0  # m above the origin, the highest layer
# m/s: a small fixed wing stalls above 5 and is not one beyond 60 (100 m/s is 360 km/h; the
# stub's and ArduPlane's default airframes fly 9-22 m/s)
AIRSPEED_RANGE = (5.0, 60.0)
BANK_RANGE = (5.0, 75.0)  # deg
TELEMETRY_TIMEOUT_RANGE = (0.2, 10.0)  # s: beyond 10 s the telemetry failsafe is off in effect
PEER_TIMEOUT_RANGE = (0.2, 30.0)  # s
MAX_GAIN = 1e4
# The gains in 1/s and 1/s² set time scales: sqrt(K_r) above 3.2 rad/s (a 2 s period), or a
# damping time 1/K_rdot below 0.1 s (one tick), asks a faster response than a fixed wing's course
# (autopilot.tau_course, 2.5 s) and roll (0.4 s on ArduPlane) give: the loop chatters on its limits.
RATE_GAIN_MAX = {"K_r": 10.0, "K_rdot": 10.0, "K_vl_r": 10.0, "K_vl_v": 10.0}
TICK_S = 0.1  # s, the daemon's tick: one GLOBAL_POSITION_INT at the 10 Hz the daemon asks for
MIN_VERTICAL_MARGIN = 2.0  # m: altitude holds are good to a few metres, not to less
#: Keys that used to exist, and why they are gone: refused with that reason, not ignored.
REMOVED_KEYS = {
    "peers.rate_hz": "no longer used (removed): states are published at every tick, 10 Hz of the "
                     "autopilot's position",
}


class MissionError(VlswarmError, ValueError):
    """A mission file that cannot be flown; the message names the key and the value."""


@dataclass(frozen=True, slots=True)
class Point:
    """A horizontal point in the mission's local frame (metres east and north of the origin)."""

    east: float
    north: float

    def as_tuple(self) -> tuple[float, float]:
        return (self.east, self.north)


@dataclass(frozen=True, slots=True)
class Origin:
    """Origin of the shared local ENU frame: latitude, longitude (deg) and altitude AMSL (m)."""

    lat: float
    lon: float
    alt: float = 0.0

    def to_enu(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, self.lat, self.lon, self.alt)
        return (float(e), float(n), float(u))

    def to_geodetic(self, east: float, north: float, up: float) -> tuple[float, float, float]:
        lat, lon, alt = pymap3d.enu2geodetic(east, north, up, self.lat, self.lon, self.alt)
        return (float(lat), float(lon), float(alt))


@dataclass(frozen=True, slots=True)
class Team:
    """Who flies: the swarm's name (its Zenoh key prefix) and the autopilots' system ids."""

    name: str
    sysids: tuple[int, ...]

    @property
    def n(self) -> int:
        return len(self.sysids)


@dataclass(frozen=True, slots=True)
class Envelope:
    """What the airframe can do; every command stays inside it.

    ``max_climb``/``max_sink`` (m/s, ArduPlane's TECS_CLMB_MAX/TECS_SINK_MAX) are not commanded
    (each aircraft holds one layer); onboard/adapters/telemetry.py uses them to refuse vertical speeds
    and altitude jumps the airframe cannot produce.
    """

    airspeed_min: float = 10.0
    airspeed_max: float = 22.0
    max_bank_deg: float = 35.0
    max_climb: float = 4.0
    max_sink: float = 4.0

    @property
    def max_lateral_accel(self) -> float:
        """Lateral acceleration of a coordinated turn at the bank limit, g·tan(bank)."""
        return G * math.tan(math.radians(self.max_bank_deg))

    def max_turn_rate(self, speed: float) -> float:
        """Turn rate (rad/s) at the bank limit: g·tan(bank)/V."""
        return self.max_lateral_accel / max(speed, 1e-3)


@dataclass(frozen=True, slots=True)
class Altitudes:
    """Each agent holds its own layer: base + step·(index of its sysid in the team list)."""

    base: float = 60.0
    step: float = 20.0


@dataclass(frozen=True, slots=True)
class Waiting:
    """Phases 1-2: the waiting circle about the beacon X_c (Table I, columns 1-2)."""

    center: Point
    R0: float
    omega0: float
    wp0: Point
    M: int | None = None  # None: the splay, M = N

    @property
    def V0(self) -> float:
        """Nominal speed on the circle, |omega0|·R0."""
        return abs(self.omega0) * self.R0

    @property
    def direction(self) -> float:
        """+1 for counter-clockwise circling, -1 for clockwise."""
        return 1.0 if self.omega0 > 0 else -1.0


@dataclass(frozen=True, slots=True)
class Formation:
    """Phases 3-4: formation distance d0 and the phase constraint (Cor. 2.4)."""

    d0: float = 30.0
    constraint_bearing_deg: float | None = 0.0  # compass bearing from the VL; None: no constraint

    @property
    def theta_d(self) -> float | None:
        """The constraint as a math angle in the ENU frame (0 = east, pi/2 = north)."""
        if self.constraint_bearing_deg is None:
            return None
        return math.radians(90.0 - self.constraint_bearing_deg)


@dataclass(frozen=True, slots=True)
class Route:
    """Phase 4: the waypoints WP1, WP2, ... tracked by the virtual leader."""

    waypoints: tuple[Point, ...]
    acceptance_radius: float = 25.0


@dataclass(frozen=True, slots=True)
class Gains:
    """Controller gains, in the paper's names (Eq. 3, Section IV-B).

    The paper printed K_theta = 0.175 with u_theta divided by r; we fly K_theta scaled by V0²
    (0.175·15² ≈ 39), which gives splay in tens of seconds instead of tens of minutes.
    """

    K_r: float = 0.15
    K_rdot: float = 1.0
    K_rtheta: float = 0.0
    K_theta: float = 39.0
    K_thetadot: float = 200.0
    K_thetad: float = 39.0
    K_pattern: float = 1.0  # |K_m| of the potential: K_m > 0 for m < M, K_M < 0 (Thm 2.1)
    simplified: bool = True  # the flight-simplified law of Section IV-B
    K_vl_r: float = 0.05  # VL circling guidance (u_d of Phase 3): radial stiffness
    K_vl_v: float = 0.3  # VL guidance: velocity tracking (Phases 3 and 4)
    vl_max_accel: float = 100.0  # m/s², cap on the VL's acceleration on the route


LONE_BEHAVIOURS = ("route", "hold")


class OnStop(StrEnum):
    """The mode the daemon leaves its aircraft in when it stops in flight (a signal, an internal
    error): commanded and confirmed before it exits (onboard/agent/supervisor.py)."""

    LOITER = "loiter"  # circles where it is: an operator nearby takes over
    RTL = "rtl"  # flies home: an aircraft beyond the operator's reach comes back by itself


@dataclass(frozen=True, slots=True)
class Safety:
    """Anti-collision (Section III-B) and what a team reduced to one aircraft does.

    The potential acts on horizontal distance between aircraft less than ``vertical_margin``
    apart in altitude (altitude holds are good to a few metres, not to zero: two layers closer
    than that are one layer); pairs farther apart vertically are left to their layers. It is
    evaluated at the horizontal closest approach within ``horizon_s`` on the current relative
    velocity, so that two aircraft on a collision course turn before they are inside ``radius``.

    ``lone``: a survivor alone in Phases 2-4 either flies on as its own virtual leader
    ("route": the waiting circle in Phase 3, the waypoints in Phase 4, then circles the last
    one) or stops the mission ("hold": circles the waiting circle with the Phase 1 law in
    Phases 2-3, and the waypoint it was flying to in Phase 4), until an operator's command.

    ``on_stop``: what the daemon hands its aircraft to when it stops in flight (:class:`OnStop`).
    """

    radius: float = 15.0  # active only inside this horizontal distance
    # 60 pushed 0.06 m/s² at 8 m: two fixed wings on a collision course met within 1 m. 3000
    # gives 2.7 m/s² there (40 % of the bank limit's turn) and kept >= 9.4 m in the crossings
    # of tests/sitl/test_sim_safety.py.
    gain: float = 3000.0
    min_separation: float = 8.0  # the safety distance a flight is judged against
    vertical_margin: float = 10.0  # m: pairs closer than this in altitude are judged horizontally
    horizon_s: float = 5.0  # s of look-ahead to the closest approach; 0: the present distance
    lone: str = "route"
    on_stop: OnStop = OnStop.LOITER


@dataclass(frozen=True, slots=True)
class Transitions:
    """Thresholds of the phase manager."""

    radius_tol: float = 5.0  # |r - r0| of every member, m
    potential_eps: float = 0.015  # U - U* below this (GPS noise alone gives ~0.008 at r0 = 17 m)
    dwell_s: float = 20.0  # criteria held this long: longer than a trough of the splay's ~50 s damped swing
    sync_spread_deg: float = 12.0  # max phase distance from the team's mean in Phase 2
    xd_tol_deg: float = 10.0  # VL within this arc of X_d
    formation_tol: float = 2.0  # |r - r0| of every member before leaving at X_d, m (settled formation)
    filter_s: float = 2.0  # s, low-pass on the criteria so that GPS noise does not reset a dwell
    # Phase 2 brings every aircraft to one phase on the waiting circle: on one layer that is a
    # collision. false: `go` leads from the Phase 1 splay straight to the formation (Phase 3).
    synchronise: bool = True


LATERAL_MODES = ("roll", "heading")


@dataclass(frozen=True, slots=True)
class AutopilotSettings:
    """How accelerations become GUIDED commands, and how often they may be sent."""

    tau_speed: float = 3.0  # s, airspeed response time the conversion assumes
    tau_course: float = 2.5  # s, course response time (ArduPlane heading hold)
    deadband_speed: float = 0.2  # m/s
    deadband_course_deg: float = 1.0
    deadband_alt: float = 0.5  # m
    max_commands_per_s: float = 15.0  # link budget for all three commands together
    telemetry_timeout: float = 2.0  # s without telemetry: stop commanding
    # How the turn is asked: "roll" forces the bank with SET_ATTITUDE_TARGET (roll only; ArduPlane
    # GUIDED keeps TECS on pitch and throttle, and falls back to loitering its guided point 3 s
    # after the last one, so a dead companion leaves a circling aircraft); "heading" uses
    # GUIDED_CHANGE_HEADING, a proportional-only heading hold that ArduPlane keeps forever.
    lateral: str = "roll"
    # s, a first-order low-pass on the velocity the laws fly on (their own, and the one published
    # to the peers); 0 = off. ArduPlane SITL's airframe answers a roll with a lateral velocity
    # swing at ~4.6 rad/s (1.3 m/s for 5 deg), six times what the bank alone gives, and the laws'
    # velocity feedback (0.5-0.7 /s at r0 = 17 m) closed that loop: the roll rang at 1.4 s
    # (docs/design.md).
    velocity_filter_s: float = 0.0


@dataclass(frozen=True, slots=True)
class WindSettings:
    """How the core handles the wind (onboard/law/wind.py).

    The laws are in the ground frame; in a wind W the airspeed a ground speed V needs ranges
    over [V - W, V + W] with the course. With ``adapt_speed`` the nominal ground speed of
    Table I (V0 = |omega0|·R0 on the circles, and the VL's speed on the route) is raised or
    lowered just enough for that range to keep ``airspeed_margin`` from each envelope limit;
    in calm air, or a wind that already fits, it is the mission's V0.
    """

    adapt_speed: bool = True
    airspeed_margin: float = 1.5  # m/s kept from airspeed_min and airspeed_max for control
    filter_s: float = 20.0  # s, time constant of the wind estimate


@dataclass(frozen=True, slots=True)
class PeerSettings:
    """The peer link: when a silent peer is gone (states go out at every tick), and how far a
    peer's clock may be from ours (s): refused beyond ``max_clock_offset``, a warning beyond
    ``warn_clock_offset``; within, each peer's offset is estimated and its states aged on it."""

    timeout: float = 1.0
    max_clock_offset: float = 10.0
    warn_clock_offset: float = 1.0


@dataclass(frozen=True, slots=True)
class Mission:
    """A whole mission file."""

    team: Team
    origin: Origin
    waiting: Waiting
    route: Route
    envelope: Envelope = field(default_factory=Envelope)
    altitudes: Altitudes = field(default_factory=Altitudes)
    formation: Formation = field(default_factory=Formation)
    gains: Gains = field(default_factory=Gains)
    safety: Safety = field(default_factory=Safety)
    transitions: Transitions = field(default_factory=Transitions)
    autopilot: AutopilotSettings = field(default_factory=AutopilotSettings)
    peers: PeerSettings = field(default_factory=PeerSettings)
    wind: WindSettings = field(default_factory=WindSettings)

    @property
    def V0(self) -> float:
        return self.waiting.V0

    def altitude_of(self, sysid: int) -> float:
        """The altitude layer (m above the origin) that `sysid` holds for the whole flight."""
        return self.altitudes.base + self.altitudes.step * self.team.sysids.index(sysid)

    def formation_radius(self, n: int) -> float:
        """r0 of Phases 3-4, d0 / (2 sin(pi/N)) (Table I); 0 for a team of one."""
        return self.formation_radius_of(self.formation.d0, n)

    @staticmethod
    def formation_radius_of(d0: float, n: int) -> float:
        """d0 / (2 sin(pi/N)) (Table I), 0 for a team of one."""
        return d0 / (2.0 * math.sin(math.pi / n)) if n > 1 else 0.0


# ---------------------------------------------------------------------------------------------
# Loading


def load(path: str | Path, sysids: Sequence[int] | None = None) -> Mission:
    """Read and validate a mission file; raises MissionError naming the problem.

    ``sysids``: validate it for that team instead of ``team.sysids`` (``vl-sitl sim -n``): the
    checks on the team's size (M divides N, the highest layer, the splay on one layer) hold for
    the team that flies.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise MissionError(f"cannot read mission file {str(p)!r}: {exc.strerror}") from None
    return loads(text, source=str(p), sysids=sysids)


def loads(text: str, source: str = "<mission>", sysids: Sequence[int] | None = None) -> Mission:
    """Validate a mission given as TOML text (``sysids`` as for :func:`load`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{source}: not valid TOML: {exc}") from None
    if sysids is not None and isinstance(doc.get("team"), dict):
        doc["team"]["sysids"] = list(sysids)
    try:
        return _build(doc)
    except MissionError as exc:
        raise MissionError(f"{source}: {exc}") from None


_SECTIONS = {
    "team", "origin", "waiting", "route", "envelope", "altitudes", "formation", "gains",
    "safety", "transitions", "autopilot", "peers", "wind",
}


def _build(doc: dict[str, Any]) -> Mission:
    # Warnings are logged only once the whole mission is accepted: a refused one is one line.
    warn: list[tuple[Any, ...]] = []
    _no_unknown(doc, _SECTIONS, "")
    for required in ("team", "origin", "waiting", "route"):
        if required not in doc:
            raise MissionError(f"missing section [{required}]")
    origin = _dataclass(Origin, _table(doc, "origin"), "origin")
    if not (-90 <= origin.lat <= 90 and -180 <= origin.lon <= 180):
        raise MissionError(f"origin = ({origin.lat}, {origin.lon}): latitude/longitude out of range")
    if abs(origin.lat) > 85:
        raise MissionError(f"origin.lat = {origin.lat}: the local frame is not flat this close to a pole")
    _within(origin.alt, "origin.alt", -500.0, 9000.0, "m AMSL")
    if origin.lat == 0.0 and origin.lon == 0.0:
        warn.append(("origin = (0, 0): the value of an unset field; ArduPlane also reports 0, 0 before its "
                     "EKF has an origin, which the daemon takes as no position",))
    team_t = _table(doc, "team")
    _no_unknown(team_t, {"name", "sysids"}, "team")
    name = team_t.get("name", "vlswarm")
    try:
        check_swarm(name)  # the key space's one rule: the name is the Zenoh key prefix
    except KeyspaceError:
        raise MissionError(f"team.name = {name!r}: use {SWARM_RULE} (it is the Zenoh key prefix)") from None
    sysids = team_t.get("sysids")
    if not isinstance(sysids, list) or not sysids:
        raise MissionError(f"team.sysids = {sysids!r}: a non-empty list of system ids")
    for s in sysids:
        if not isinstance(s, int) or isinstance(s, bool) or not 1 <= s <= 254:
            raise MissionError(f"team.sysids: {s!r} is not a system id in 1..254")
    if len(set(sysids)) != len(sysids):
        raise MissionError(f"team.sysids = {sysids!r}: duplicate system id")
    team = Team(name=name, sysids=tuple(sysids))

    envelope = _dataclass(Envelope, doc.get("envelope", {}), "envelope")
    _positive(envelope, "envelope", ("airspeed_min", "airspeed_max", "max_climb", "max_sink"))
    if envelope.airspeed_max <= envelope.airspeed_min:
        raise MissionError(
            f"envelope.airspeed_max = {envelope.airspeed_max}: must exceed airspeed_min "
            f"= {envelope.airspeed_min}"
        )
    _within(envelope.airspeed_min, "envelope.airspeed_min", AIRSPEED_RANGE[0], AIRSPEED_RANGE[1], "m/s")
    _within(envelope.airspeed_max, "envelope.airspeed_max", AIRSPEED_RANGE[0], AIRSPEED_RANGE[1], "m/s")
    if not BANK_RANGE[0] <= envelope.max_bank_deg <= BANK_RANGE[1]:
        raise MissionError(f"envelope.max_bank_deg = {envelope.max_bank_deg}: outside 5..75")
    _within(envelope.max_climb, "envelope.max_climb", 0.5, 30.0, "m/s")
    _within(envelope.max_sink, "envelope.max_sink", 0.5, 30.0, "m/s")

    w = dict(_table(doc, "waiting"))
    _no_unknown(w, {f.name for f in fields(Waiting)}, "waiting")
    for req in ("center", "R0", "omega0"):
        if req not in w:
            raise MissionError(f"waiting.{req} is required")
    center = _near(_point(w["center"], "waiting.center", origin), "waiting.center")
    R0 = _number(w["R0"], "waiting.R0")
    if R0 <= 0:
        raise MissionError(f"waiting.R0 = {R0}: the circling radius must be positive")
    _within(R0, "waiting.R0", 0.0, 5000.0, "m")
    omega0 = _number(w["omega0"], "waiting.omega0")
    if omega0 == 0:
        raise MissionError("waiting.omega0 = 0: the waiting circle needs a circling speed")
    wp0 = (
        _near(_point(w["wp0"], "waiting.wp0", origin), "waiting.wp0")
        if "wp0" in w
        else Point(center.east, center.north - R0)
    )
    M = w.get("M")
    if M is not None and (not isinstance(M, int) or isinstance(M, bool) or M < 1 or team.n % M):
        raise MissionError(f"waiting.M = {M!r}: must be a divisor of N = {team.n} (the team's size)")
    waiting = Waiting(center=center, R0=R0, omega0=omega0, wp0=wp0, M=M)
    V0 = waiting.V0
    if not envelope.airspeed_min < V0 < envelope.airspeed_max:
        raise MissionError(
            f"waiting.omega0 = {omega0}, waiting.R0 = {R0}: V0 = {V0:.1f} m/s is outside the "
            f"envelope {envelope.airspeed_min}..{envelope.airspeed_max} m/s"
        )
    turn_needed = V0 * abs(omega0)
    if turn_needed > 0.8 * envelope.max_lateral_accel:
        raise MissionError(
            f"waiting.R0 = {R0}: circling at V0 = {V0:.1f} m/s needs {turn_needed:.1f} m/s² of "
            f"lateral acceleration, more than 80 % of the bank limit allows"
        )

    r = dict(_table(doc, "route"))
    _no_unknown(r, {"waypoints", "acceptance_radius"}, "route")
    wps = r.get("waypoints")
    if not isinstance(wps, list) or not wps:
        raise MissionError(f"route.waypoints = {wps!r}: at least one waypoint is required")
    points = tuple(_near(_point(p, f"route.waypoints[{i}]", origin), f"route.waypoints[{i}]")
                   for i, p in enumerate(wps))
    # Not Route.acceptance_radius: with slots=True that is the slot's descriptor, not 25.0.
    default_acc = Route.__dataclass_fields__["acceptance_radius"].default
    acc = _number(r.get("acceptance_radius", default_acc), "route.acceptance_radius")
    if acc <= 0:
        raise MissionError(f"route.acceptance_radius = {acc}: must be positive")
    _within(acc, "route.acceptance_radius", 0.0, 2000.0, "m")
    if acc < V0 * TICK_S * (1 - 1e-9):  # 15 x 0.1 is 1.5000000000000002: the bound itself is flyable
        raise MissionError(
            f"route.acceptance_radius = {acc:g}: below V0 x {TICK_S:g} s = {V0 * TICK_S:.1f} m, the virtual "
            "leader's travel in one tick: it can pass a waypoint between two ticks and circle it for ever"
        )
    d1 = math.dist(points[0].as_tuple(), center.as_tuple())
    if d1 <= R0:
        raise MissionError(
            f"route.waypoints[0] is {d1:.0f} m from the circle's centre, inside R0 = {R0}: the "
            "departure point X_d needs WP1 outside the waiting circle"
        )
    route = Route(waypoints=points, acceptance_radius=acc)
    _check_area(waiting, route)

    altitudes = _dataclass(Altitudes, doc.get("altitudes", {}), "altitudes")
    if altitudes.base < MIN_BASE_ALT:
        raise MissionError(f"altitudes.base = {altitudes.base}: the lowest layer must be at least "
                           f"{MIN_BASE_ALT:g} m above the origin")
    if altitudes.step < 0:
        raise MissionError(f"altitudes.step = {altitudes.step}: must not be negative")
    top = altitudes.base + altitudes.step * (team.n - 1)
    if top > MAX_TOP_ALT:
        raise MissionError(f"altitudes.step = {altitudes.step}: the highest layer would be {top:g} m above "
                           f"the origin (at most {MAX_TOP_ALT:g})")
    formation = _dataclass(Formation, doc.get("formation", {}), "formation")
    if formation.constraint_bearing_deg is not None:
        _within(formation.constraint_bearing_deg, "formation.constraint_bearing_deg", -360.0, 360.0, "deg")
    if formation.d0 <= 0:
        raise MissionError(f"formation.d0 = {formation.d0}: the formation distance must be positive")
    _within(formation.d0, "formation.d0", 0.0, 2000.0, "m")
    gains = _dataclass(Gains, doc.get("gains", {}), "gains")
    for g in fields(Gains):
        v = getattr(gains, g.name)
        if isinstance(v, float) and v < 0:
            raise MissionError(f"gains.{g.name} = {v}: gains must not be negative")
        if isinstance(v, float) and v > MAX_GAIN:
            raise MissionError(f"gains.{g.name} = {v}: above {MAX_GAIN:g}, not a gain this controller "
                               "can fly (a unit or exponent typo?)")
        if g.name in RATE_GAIN_MAX and v > RATE_GAIN_MAX[g.name]:
            raise MissionError(f"gains.{g.name} = {v:g}: above {RATE_GAIN_MAX[g.name]:g}, a response faster "
                               "than a fixed wing's course and roll follow (the default is "
                               f"{getattr(Gains(), g.name):g})")
    for name in ("K_r", "K_rdot", "K_theta", "K_pattern", "vl_max_accel"):
        if getattr(gains, name) <= 0:
            raise MissionError(f"gains.{name} = {getattr(gains, name)}: must be positive (Theorem 2.2)")
    safety = _dataclass(Safety, doc.get("safety", {}), "safety")
    _positive(safety, "safety", ("radius", "gain", "min_separation", "vertical_margin"))
    if safety.horizon_s < 0:
        raise MissionError(f"safety.horizon_s = {safety.horizon_s}: must not be negative")
    if safety.lone not in LONE_BEHAVIOURS:
        raise MissionError(f"safety.lone = {safety.lone!r}: one of {', '.join(map(repr, LONE_BEHAVIOURS))}")
    if safety.on_stop not in tuple(OnStop):
        raise MissionError(f"safety.on_stop = {safety.on_stop!r}: one of {', '.join(repr(str(o)) for o in OnStop)}")
    safety = replace(safety, on_stop=OnStop(safety.on_stop))
    if safety.min_separation >= safety.radius:
        raise MissionError(
            f"safety.min_separation = {safety.min_separation}: must be below safety.radius = "
            f"{safety.radius}, where anti-collision starts acting"
        )
    _within(safety.radius, "safety.radius", 0.0, 500.0, "m")
    _within(safety.min_separation, "safety.min_separation", 2.0, 500.0, "m")  # below 2 m: a wingspan
    _within(safety.gain, "safety.gain", 0.0, MAX_GAIN, "")
    _within(safety.vertical_margin, "safety.vertical_margin", MIN_VERTICAL_MARGIN, 500.0,
            "m (altitude holds are good to a few metres: a smaller margin takes altitude noise for separation)")
    _within(safety.horizon_s, "safety.horizon_s", 0.0, 60.0, "s")
    _check_separation(team, altitudes, formation, safety, waiting, warn)
    push = _push_at(safety.min_separation, safety)
    if team.n > 1 and push < 0.1 * envelope.max_lateral_accel:
        warn.append(("safety.gain = %g: the anti-collision pushes %.2f m/s² at safety.min_separation = %g m, "
                     "less than 10 %% of the bank limit's %.1f m/s² (60 pushed 0.06 m/s² at 8 m, and two "
                     "aircraft on a collision course met within 1 m)", safety.gain, push,
                     safety.min_separation, envelope.max_lateral_accel))
    transitions = _dataclass(Transitions, doc.get("transitions", {}), "transitions")
    _positive(transitions, "transitions", tuple(f.name for f in fields(Transitions) if f.name != "synchronise"))
    if team.n > 1 and transitions.synchronise and altitudes.step < safety.vertical_margin:
        raise MissionError(
            f"altitudes.step = {altitudes.step:g}: below safety.vertical_margin = "
            f"{safety.vertical_margin:g}, the aircraft share one layer, where Phase 2 (every "
            "aircraft synchronised to one phase on the waiting circle) is a collision; set "
            f"altitudes.step >= {safety.vertical_margin:g}, or transitions.synchronise = false "
            "to go from the Phase 1 splay straight to the formation"
        )
    # Tolerances wider than what they measure would make a criterion always true.
    _within(transitions.dwell_s, "transitions.dwell_s", 0.0, 600.0, "s")
    _within(transitions.filter_s, "transitions.filter_s", 0.1, 600.0, "s")  # 0.1 s: one tick
    _within(transitions.radius_tol, "transitions.radius_tol", 0.0, R0, "m (waiting.R0)")
    if team.n > 1:  # a team of one has no formation to be settled in
        _within(transitions.formation_tol, "transitions.formation_tol", 0.0,
                Mission.formation_radius_of(formation.d0, team.n), "m (the formation's radius)")
    _within(transitions.sync_spread_deg, "transitions.sync_spread_deg", 0.0, 180.0, "deg")
    _within(transitions.xd_tol_deg, "transitions.xd_tol_deg", 0.0, 180.0, "deg")
    # |p_1| from 0 to 1 alone spans K_1·N/2 of the potential (Eq. 1): an eps that wide accepts any pattern.
    _within(transitions.potential_eps, "transitions.potential_eps", 0.0, 0.5 * gains.K_pattern * team.n,
            "(half of K_pattern x N)")
    autopilot = _dataclass(AutopilotSettings, doc.get("autopilot", {}), "autopilot")
    optional = ("lateral", "velocity_filter_s")  # a string, and a filter that may be off
    _positive(autopilot, "autopilot", tuple(f.name for f in fields(AutopilotSettings) if f.name not in optional))
    _within(autopilot.velocity_filter_s, "autopilot.velocity_filter_s", 0.0, 5.0, "s")
    if autopilot.lateral not in LATERAL_MODES:
        raise MissionError(f"autopilot.lateral = {autopilot.lateral!r}: expected one of {', '.join(LATERAL_MODES)}")
    _within(autopilot.telemetry_timeout, "autopilot.telemetry_timeout", *TELEMETRY_TIMEOUT_RANGE, "s")
    _within(autopilot.tau_speed, "autopilot.tau_speed", 0.1, 60.0, "s")
    _within(autopilot.tau_course, "autopilot.tau_course", 0.1, 60.0, "s")
    _within(autopilot.max_commands_per_s, "autopilot.max_commands_per_s", 1.0, 100.0, "")
    _within(autopilot.deadband_speed, "autopilot.deadband_speed", 0.0, 5.0, "m/s")
    _within(autopilot.deadband_course_deg, "autopilot.deadband_course_deg", 0.0, 30.0, "deg")
    _within(autopilot.deadband_alt, "autopilot.deadband_alt", 0.0, 20.0, "m")
    peers_t = _table(doc, "peers")
    for k in peers_t:
        if f"peers.{k}" in REMOVED_KEYS:
            raise MissionError(f"peers.{k} = {peers_t[k]!r}: {REMOVED_KEYS[f'peers.{k}']}; delete the key")
    peers = _dataclass(PeerSettings, peers_t, "peers")
    _within(peers.timeout, "peers.timeout", *PEER_TIMEOUT_RANGE, "s")
    _positive(peers, "peers", ("max_clock_offset", "warn_clock_offset"))
    if peers.warn_clock_offset > peers.max_clock_offset:
        raise MissionError(
            f"peers.warn_clock_offset = {peers.warn_clock_offset}: must not exceed "
            f"peers.max_clock_offset = {peers.max_clock_offset}"
        )
    _within(peers.max_clock_offset, "peers.max_clock_offset", 0.0, 300.0, "s")
    if peers.timeout > 5.0:
        warn.append(("peers.timeout = %g s: a lost peer's last state is flown around for that long", peers.timeout))
    if autopilot.telemetry_timeout > 5.0:
        warn.append(("autopilot.telemetry_timeout = %g s: for that long the daemon commands an aircraft it "
                     "no longer hears", autopilot.telemetry_timeout))
    wind = _dataclass(WindSettings, doc.get("wind", {}), "wind")
    _positive(wind, "wind", ("filter_s",))
    _within(wind.filter_s, "wind.filter_s", 0.1, 600.0, "s")
    margin = min(V0 - envelope.airspeed_min, envelope.airspeed_max - V0)
    if margin < 2.0:
        warn.append(("waiting: V0 = %.1f m/s is %.1f m/s from the envelope %g..%g m/s; the controller has "
                     "little room to speed up or slow down", V0, margin, envelope.airspeed_min,
                     envelope.airspeed_max))
    if gains.K_thetadot == 0.0:
        warn.append(("gains.K_thetadot = 0 (as the paper flew): the along-track speed is not regulated",))
    half = 0.5 * (envelope.airspeed_max - envelope.airspeed_min)
    if not 0.0 <= wind.airspeed_margin < half:
        raise MissionError(
            f"wind.airspeed_margin = {wind.airspeed_margin}: must be in [0, {half:g}), half the "
            f"envelope {envelope.airspeed_min}..{envelope.airspeed_max} m/s"
        )
    for w_args in warn:
        log.warning(*w_args)
    return Mission(
        team=team, origin=origin, waiting=waiting, route=route, envelope=envelope,
        altitudes=altitudes, formation=formation, gains=gains, safety=safety,
        transitions=transitions, autopilot=autopilot, peers=peers, wind=wind,
    )


def _table(doc: dict[str, Any], key: str) -> dict[str, Any]:
    t = doc.get(key, {})
    if not isinstance(t, dict):
        raise MissionError(f"{key} = {t!r}: expected a table [{key}]")
    return t


def _no_unknown(t: dict[str, Any], allowed: set[str], where: str) -> None:
    for k in t:
        if k not in allowed:
            name = f"{where}.{k}" if where else k
            raise MissionError(f"unknown key {name!r} (known: {', '.join(sorted(allowed))})")


def _number(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise MissionError(f"{key} = {v!r}: expected a finite number")
    return float(v)


def _point(v: Any, key: str, origin: Origin) -> Point:
    if not isinstance(v, dict):
        raise MissionError(f"{key} = {v!r}: expected {{east = .., north = ..}} or {{lat = .., lon = ..}}")
    keys = set(v)
    if keys == {"east", "north"}:
        return Point(_number(v["east"], f"{key}.east"), _number(v["north"], f"{key}.north"))
    if keys == {"lat", "lon"}:
        lat, lon = _number(v["lat"], f"{key}.lat"), _number(v["lon"], f"{key}.lon")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise MissionError(f"{key} = {v!r}: latitude/longitude out of range")
        e, n, _ = origin.to_enu(lat, lon, origin.alt)
        return Point(e, n)
    raise MissionError(f"{key} = {v!r}: expected {{east = .., north = ..}} or {{lat = .., lon = ..}}")


def _dataclass(cls: type, t: Any, where: str) -> Any:
    if not isinstance(t, dict):
        raise MissionError(f"{where} = {t!r}: expected a table [{where}]")
    known = {f.name: f for f in fields(cls)}
    _no_unknown(t, set(known), where)
    kwargs: dict[str, Any] = {}
    for k, v in t.items():
        default = known[k].default
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise MissionError(f"{where}.{k} = {v!r}: expected true or false")
            kwargs[k] = v
        elif isinstance(default, str):
            if not isinstance(v, str):
                raise MissionError(f"{where}.{k} = {v!r}: expected a string")
            kwargs[k] = v
        elif k == "constraint_bearing_deg" and v is False:
            kwargs[k] = None  # `false` disables the phase constraint
        else:
            kwargs[k] = _number(v, f"{where}.{k}")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise MissionError(f"[{where}]: {exc}") from None


def _within(v: float, key: str, lo: float, hi: float, unit: str) -> None:
    """Refuse ``v`` outside [lo, hi] (``lo`` = 0 only bounds from above: positivity is checked apart)."""
    if not (lo <= v <= hi):
        u = f" {unit}" if unit else ""
        raise MissionError(f"{key} = {v:g}: outside {lo:g}..{hi:g}{u}")


def _near(p: Point, key: str) -> Point:
    """A point within MAX_RANGE_M of the origin: farther is a typo (lat/lon 0, km for m)."""
    d = math.hypot(p.east, p.north)
    if d > MAX_RANGE_M:
        raise MissionError(f"{key} is {d / 1000:.0f} km from the origin (at most {MAX_RANGE_M / 1000:g} km): "
                           f"east = {p.east:.0f}, north = {p.north:.0f} m")
    return p


def _check_separation(team: Team, altitudes: Altitudes, formation: Formation, safety: Safety,
                      waiting: Waiting, warn: list[tuple[Any, ...]]) -> None:
    """Neighbours on layers too close to separate them vertically must be apart horizontally.

    With the layers less than ``safety.vertical_margin`` apart, only the formation's spacing d0 separates
    polygon neighbours: it must be at least twice ``min_separation`` (the anti-collision
    potential then never has to hold them off each other for the formation to be met).
    """
    if team.n < 2:
        return
    margin = safety.vertical_margin
    if altitudes.step < margin:
        if formation.d0 < 2 * safety.min_separation:
            raise MissionError(
                f"formation.d0 = {formation.d0:g}: with altitudes.step = {altitudes.step:g} m (less than "
                f"{margin:g} m) the aircraft share a layer, so d0 must be at least 2 x safety.min_separation "
                f"= {2 * safety.min_separation:g} m"
            )
        if waiting.M is not None and team.n > waiting.M:
            raise MissionError(
                f"waiting.M = {waiting.M}: with altitudes.step = {altitudes.step:g} m (less than {margin:g} m) "
                f"the aircraft share a layer, where an M-pattern puts N/M = {team.n // waiting.M} of them at "
                f"one phase of the waiting circle, a collision; omit M (the splay, M = N) or set "
                f"altitudes.step >= {margin:g}"
            )
        chord = 2 * waiting.R0 * math.sin(math.pi / team.n)
        if chord < safety.min_separation:
            raise MissionError(
                f"waiting.R0 = {waiting.R0:g}: with altitudes.step = {altitudes.step:g} m (less than {margin:g} m) "
                f"the aircraft share a layer, where the splay's neighbours are {chord:.1f} m apart, less than "
                f"safety.min_separation = {safety.min_separation:g} m"
            )
        if chord < 2 * safety.min_separation:
            warn.append(("waiting.R0 = %g: neighbours of the splay are %.1f m apart on one layer, less than "
                         "2 x safety.min_separation", waiting.R0, chord))
    elif formation.d0 < safety.min_separation:
        warn.append(("formation.d0 = %g m is below safety.min_separation = %g m: only the altitude layers "
                     "keep the neighbours apart", formation.d0, safety.min_separation))


def _check_area(waiting: Waiting, route: Route) -> None:
    """WP0, the waiting circle (to its edge) and the waypoints within MAX_AREA_M of each other.

    Each is already within MAX_RANGE_M of the origin; this bounds the mission itself, whose
    points could otherwise be 100 km apart on either side of the origin.
    """
    points = [("waiting.wp0", waiting.wp0, 0.0), ("waiting.center", waiting.center, waiting.R0)]
    points += [(f"route.waypoints[{i}]", p, 0.0) for i, p in enumerate(route.waypoints)]
    span, a, b = max(
        (math.dist(p.as_tuple(), q.as_tuple()) + rp + rq, ka, kb)
        for i, (ka, p, rp) in enumerate(points) for kb, q, rq in points[i + 1:]
    )
    if span > MAX_AREA_M:
        raise MissionError(f"{b} is {span / 1000:.1f} km from {a} (the mission area spans at most "
                           f"{MAX_AREA_M / 1000:g} km, the waiting circle to its edge)")


def _push_at(d: float, safety: Safety) -> float:
    """The anti-collision's acceleration (m/s²) at horizontal distance ``d``: the gradient of
    gain/2·(1/d - 1/radius)² (onboard/law/anticollision.py)."""
    if d >= safety.radius:
        return 0.0
    return safety.gain * (1.0 / d - 1.0 / safety.radius) / (d * d)


def _positive(obj: Any, where: str, names: tuple[str, ...]) -> None:
    for n in names:
        v = getattr(obj, n)
        if v <= 0:
            raise MissionError(f"{where}.{n} = {v}: must be positive")
