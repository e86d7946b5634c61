"""The mission file: examples/paper.toml reproduces Section IV, and every refusal names its key."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
from typing import Any

import pytest
from support import PAPER, ROOT

from onboard.mission import MissionError, load, loads


def paper_doc() -> dict[str, Any]:
    return tomllib.loads(PAPER.read_text(encoding="utf-8"))


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def dumps(doc: dict[str, Any]) -> str:
    """Just enough TOML for mission documents: top-level tables of scalars, lists, inline tables."""
    out = []
    for section, table in doc.items():
        if isinstance(table, dict):
            out.append(f"[{section}]")
            out.extend(f"{k} = {_value(v)}" for k, v in table.items())
        else:
            out.insert(0, f"{section} = {_value(table)}")
    return "\n".join(out) + "\n"


def variant(**changes: Any) -> str:
    """paper.toml with ``section__key=value`` changes (value None deletes the key)."""
    doc = copy.deepcopy(paper_doc())
    for path, value in changes.items():
        section, _, key = path.partition("__")
        if not key:
            if value is None:
                doc.pop(section)
            else:
                doc[section] = value
            continue
        table = doc.setdefault(section, {})
        if value is None:
            table.pop(key, None)
        else:
            table[key] = value
    return dumps(doc)


def refusal(text: str) -> str:
    with pytest.raises(MissionError) as info:
        loads(text)
    return str(info.value)


def test_the_serializer_round_trips_the_example():
    assert tomllib.loads(dumps(paper_doc())) == paper_doc()
    assert loads(dumps(paper_doc())) == load(PAPER)


def test_paper_toml_reproduces_section_iv():
    m = load(PAPER)
    assert m.team.n == 3
    assert m.team.sysids == (1, 2, 3)
    assert m.waiting.R0 == 60.0
    assert m.waiting.omega0 == 0.25
    assert m.waiting.M is None  # the splay, M = N
    v0 = m.V0
    assert v0 == pytest.approx(15.0)  # the paper's 55 km/h
    assert v0 * 3.6 == pytest.approx(55.0, abs=1.0)
    assert m.formation.d0 == 30.0
    assert m.formation_radius(3) == pytest.approx(30.0 / (2 * math.sin(math.pi / 3)))
    assert m.altitudes.step == 20.0
    assert [m.altitude_of(s) for s in m.team.sysids] == [60.0, 80.0, 100.0]
    # the phase constraint: one UAV north of the VL (compass 0 deg = ENU angle pi/2)
    assert m.formation.constraint_bearing_deg == 0.0
    assert m.formation.theta_d == pytest.approx(math.pi / 2)
    assert len(m.route.waypoints) >= 2
    c = m.waiting.center
    assert math.dist(m.route.waypoints[0].as_tuple(), c.as_tuple()) > m.waiting.R0
    assert m.envelope.airspeed_min <= v0 <= m.envelope.airspeed_max
    assert m.gains.K_r == pytest.approx(0.01 * v0)
    assert m.gains.K_rdot == 0.5  # the paper flew 1.0; 0.5 on ArduPlane (docs/design.md)
    assert m.gains.K_theta == m.gains.K_thetad


def test_mission_is_frozen_and_loads_equals_load():
    m = load(PAPER)
    assert loads(PAPER.read_text(encoding="utf-8")) == m
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.waiting.R0 = 10.0  # type: ignore[misc]


def test_valid_variants_are_accepted():
    assert loads(variant(waiting__M=1)).waiting.M == 1
    assert loads(variant(waiting__M=3)).waiting.M == 3
    assert loads(variant(formation__constraint_bearing_deg=False)).formation.theta_d is None
    m = loads(variant(team__sysids=[4, 7, 9, 11, 12, 13], waiting__M=2))
    assert m.team.n == 6 and m.waiting.M == 2
    o = paper_doc()["origin"]
    m = loads(variant(waiting__center={"lat": o["lat"], "lon": o["lon"]}))
    assert abs(m.waiting.center.east) < 1e-6 and abs(m.waiting.center.north) < 1e-6


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        # M must divide N = 3
        ({"waiting__M": 2}, "waiting.M"),
        ({"waiting__M": 0}, "waiting.M"),
        ({"waiting__M": 4}, "waiting.M"),
        ({"waiting__M": 1.5}, "waiting.M"),
        ({"waiting__M": True}, "waiting.M"),
        # radii and distances
        ({"waiting__R0": -60.0}, "waiting.R0"),
        ({"waiting__R0": 0.0}, "waiting.R0"),
        ({"formation__d0": -30.0}, "formation.d0"),
        ({"route__acceptance_radius": -1.0}, "route.acceptance_radius"),
        # unknown keys, in a section and at the top level
        ({"gains__K_foo": 1.0}, "gains.K_foo"),
        ({"waiting__radius": 60.0}, "waiting.radius"),
        ({"team__leader": 1}, "team.leader"),
        ({"route__speed": 3.0}, "route.speed"),
        ({"bogus": {"x": 1}}, "bogus"),
        # waypoints
        ({"route__waypoints": []}, "route.waypoints"),
        ({"route__waypoints": None}, "route.waypoints"),
        # V0 = |omega0|·R0 outside the 10..22 m/s envelope
        ({"waiting__omega0": 0.5}, "waiting.omega0"),
        ({"waiting__omega0": 0.1}, "waiting.omega0"),
        ({"envelope__airspeed_max": 14.0}, "waiting.omega0"),
        ({"waiting__omega0": 0.0}, "waiting.omega0"),
        # values that are not numbers
        ({"waiting__R0": "sixty"}, "waiting.R0"),
        ({"waiting__R0": math.nan}, "waiting.R0"),
        ({"waiting__omega0": math.inf}, "waiting.omega0"),
        ({"gains__K_r": "0.15"}, "gains.K_r"),
        ({"gains__K_theta": True}, "gains.K_theta"),
        ({"envelope__airspeed_max": [22.0]}, "envelope.airspeed_max"),
        ({"safety__radius": {"m": 15.0}}, "safety.radius"),
        ({"gains__simplified": 1}, "gains.simplified"),
        ({"waiting__center": {"east": "0", "north": 200.0}}, "waiting.center.east"),
        ({"route__waypoints": [{"east": 500.0, "north": "far"}]}, "route.waypoints[0].north"),
        ({"route__waypoints": [{"east": 500.0, "north": 300.0}, {"east": 1.0}]}, "route.waypoints[1]"),
        # the team
        ({"team__sysids": [1, 2, 2]}, "team.sysids"),
        ({"team__sysids": []}, "team.sysids"),
        ({"team__sysids": [1, 0, 3]}, "team.sysids"),
        ({"team__sysids": [1, 2, 300]}, "team.sysids"),
        ({"team__name": "a/b"}, "team.name"),
        # WP1 inside the waiting circle: no departure point X_d
        ({"route__waypoints": [{"east": 10.0, "north": 200.0}]}, "route.waypoints[0]"),
        ({"route__waypoints": [{"east": 0.0, "north": 260.0}]}, "route.waypoints[0]"),
        # gains, envelope, safety
        ({"gains__K_theta": -1.0}, "gains.K_theta"),
        ({"gains__K_r": 0.0}, "gains.K_r"),
        ({"envelope__max_bank_deg": 80.0}, "envelope.max_bank_deg"),
        ({"envelope__airspeed_min": 25.0}, "envelope.airspeed_max"),
        ({"safety__min_separation": 20.0}, "safety.min_separation"),
        ({"altitudes__step": -20.0}, "altitudes.step"),
        ({"autopilot__max_commands_per_s": 0.0}, "autopilot.max_commands_per_s"),
        # missing sections and required keys
        ({"route": None}, "route"),
        ({"waiting__R0": None}, "waiting.R0"),
        ({"origin__lat": 95.0}, "origin"),
    ],
)
def test_refusals_name_the_key(changes, key):
    message = refusal(variant(**changes))
    assert key in message, message


def test_invalid_toml_and_unreadable_files_are_refused(tmp_path):
    assert "not valid TOML" in refusal("[team\nname = 1")
    missing = tmp_path / "nope.toml"
    with pytest.raises(MissionError) as info:
        load(missing)
    assert "nope.toml" in str(info.value)
    bad = tmp_path / "bad.toml"
    bad.write_text(variant(waiting__M=2), encoding="utf-8")
    with pytest.raises(MissionError) as info:
        load(bad)
    assert "bad.toml" in str(info.value) and "waiting.M" in str(info.value)


def test_mission_error_is_a_value_error():
    assert issubclass(MissionError, ValueError)


# ---------------------------------------------------------------------------------------------
# Physical sense: the 23 fuzzed files once accepted, and their like, are each refused by name.

FUZZED = [
    # one altitude layer, formation neighbours 1 m apart with an 8 m safety distance
    ({"altitudes__step": 0.0, "formation__d0": 1.0, "safety__min_separation": 8.0}, "formation.d0"),
    ({"altitudes__step": 0.0, "formation__d0": 15.9, "transitions__synchronise": False}, "formation.d0"),
    ({"altitudes__step": 5.0, "formation__d0": 10.0}, "formation.d0"),  # 5 m layers < 8 m, d0 < 16
    ({"altitudes__base": 0.5}, "altitudes.base"),
    ({"altitudes__base": 9.9}, "altitudes.base"),
    ({"altitudes__step": 3000.0}, "altitudes.step"),  # the third layer 6060 m above the origin
    ({"waiting__wp0": {"lat": 0.0, "lon": 0.0}}, "waiting.wp0"),  # ~4,800 km from Toulouse
    ({"waiting__center": {"lat": 10.0, "lon": 10.0}}, "waiting.center"),
    ({"route__waypoints": [{"east": 500.0, "north": 300.0}, {"east": 1.0e7, "north": 0.0}]},
     "route.waypoints[1]"),
    ({"route__waypoints": [{"east": 50_001.0, "north": 0.0}]}, "route.waypoints[0]"),
    ({"autopilot__telemetry_timeout": 1e9}, "autopilot.telemetry_timeout"),  # failsafe off
    ({"autopilot__telemetry_timeout": 0.1}, "autopilot.telemetry_timeout"),
    ({"peers__timeout": 1e9}, "peers.timeout"),
    ({"peers__timeout": 0.001}, "peers.timeout"),
    ({"envelope__airspeed_min": 0.1}, "envelope.airspeed_min"),
    ({"envelope__airspeed_max": 1000.0}, "envelope.airspeed_max"),
    ({"envelope__airspeed_min": 15.0}, "waiting.omega0"),  # V0 = 15 on the limit: no room
    ({"envelope__airspeed_max": 15.0}, "waiting.omega0"),
    ({"envelope__max_bank_deg": 4.0}, "envelope.max_bank_deg"),
    ({"envelope__max_climb": 100.0}, "envelope.max_climb"),
    ({"gains__K_thetadot": 1e12}, "gains.K_thetadot"),
    ({"gains__K_r": 10001.0}, "gains.K_r"),
    ({"safety__gain": 1e9}, "safety.gain"),
    ({"safety__radius": 1e6}, "safety.radius"),
    ({"safety__horizon_s": 1e9}, "safety.horizon_s"),
    ({"safety__vertical_margin": 1e9}, "safety.vertical_margin"),
    ({"waiting__R0": 1e6}, "waiting.R0"),
    ({"formation__d0": 1e6}, "formation.d0"),
    ({"route__acceptance_radius": 1e6}, "route.acceptance_radius"),
    ({"origin__alt": 1e6}, "origin.alt"),
    ({"origin__lat": 89.9}, "origin.lat"),
    ({"autopilot__tau_speed": 1e9}, "autopilot.tau_speed"),
    ({"transitions__dwell_s": 1e9}, "transitions.dwell_s"),
    # tolerances and deadbands so wide that a criterion always holds or a command never goes
    ({"autopilot__deadband_alt": 5e11}, "autopilot.deadband_alt"),
    ({"autopilot__deadband_speed": 200.0}, "autopilot.deadband_speed"),
    ({"autopilot__deadband_course_deg": 100.0}, "autopilot.deadband_course_deg"),
    ({"autopilot__max_commands_per_s": 0.015}, "autopilot.max_commands_per_s"),
    ({"formation__constraint_bearing_deg": 1e9}, "formation.constraint_bearing_deg"),
    ({"transitions__xd_tol_deg": 1e13}, "transitions.xd_tol_deg"),
    ({"transitions__sync_spread_deg": 1.2e7}, "transitions.sync_spread_deg"),
    ({"transitions__potential_eps": 1.5e10}, "transitions.potential_eps"),
    ({"transitions__radius_tol": 5e6}, "transitions.radius_tol"),
    ({"transitions__formation_tol": 200.0}, "transitions.formation_tol"),
    ({"transitions__filter_s": 0.002}, "transitions.filter_s"),
    ({"wind__filter_s": 0.02}, "wind.filter_s"),
    ({"safety__min_separation": 0.08}, "safety.min_separation"),
    ({"gains__vl_max_accel": 0.0}, "gains.vl_max_accel"),
    ({"team__name": "alpha:1"}, "team.name"),
    ({"team__name": "a b"}, "team.name"),
    ({"team__name": "alpha\n"}, "team.name"),
    ({"team__name": "\u0665"}, "team.name"),  # an Arabic-Indic digit: not ASCII
    ({"team__name": "x" * 65}, "team.name"),
    # an envelope no small fixed wing flies: 61 m/s is 220 km/h
    ({"envelope__airspeed_max": 61.0}, "envelope.airspeed_max"),
    ({"envelope__airspeed_min": 4.9}, "envelope.airspeed_min"),
    # gains in 1/s and 1/s² asking a response faster than the course and the roll follow
    ({"gains__K_r": 10.5}, "gains.K_r"),
    ({"gains__K_rdot": 50.0}, "gains.K_rdot"),
    ({"gains__K_vl_r": 100.0}, "gains.K_vl_r"),
    ({"gains__K_vl_v": 30.0}, "gains.K_vl_v"),
    # 1 m of altitude noise would count as vertical separation
    ({"safety__vertical_margin": 1.0}, "safety.vertical_margin"),
    # below V0 x 0.1 s = 1.5 m: the VL can pass WP1 between two ticks
    ({"route__acceptance_radius": 1.0}, "route.acceptance_radius"),
    # each point within 50 km of the origin, but 60 km (WP2 to WP3) and 50.8 km (WP0 to WP2) apart
    ({"route__waypoints": [{"east": 500.0, "north": 300.0}, {"east": 40_000.0, "north": 0.0},
                           {"east": -20_000.0, "north": 0.0}]}, "route.waypoints[2]"),
    ({"waiting__wp0": {"east": -49_900.0, "north": 0.0}}, "waiting.wp0"),
    # one layer: an M-pattern stacks N/M aircraft at one phase of the waiting circle
    ({"altitudes__step": 0.0, "transitions__synchronise": False, "waiting__M": 1}, "waiting.M"),
    ({"altitudes__step": 5.0, "transitions__synchronise": False, "team__sysids": [1, 2, 3, 4],
      "waiting__M": 2}, "waiting.M"),
    # one layer: 20 aircraft splayed on a 20 m circle are 6.3 m apart, less than the 8 m safety distance
    ({"altitudes__step": 0.0, "transitions__synchronise": False, "team__sysids": list(range(1, 21)),
      "waiting__R0": 20.0, "waiting__omega0": 0.6}, "waiting.R0"),
]


@pytest.mark.parametrize(("changes", "key"), FUZZED)
def test_missions_without_physical_sense_are_refused_by_key(changes, key):
    message = refusal(variant(**changes))
    assert key in message, message
    assert "\n" not in message  # one line


def test_refusals_name_the_value():
    assert "1e+09" in refusal(variant(autopilot__telemetry_timeout=1e9))
    assert "4" in refusal(variant(waiting__wp0={"lat": 0.0, "lon": 0.0})) and " km " in refusal(
        variant(waiting__wp0={"lat": 0.0, "lon": 0.0}))
    assert "'alpha:1'" in refusal(variant(team__name="alpha:1"))
    assert "d0 = 1" in refusal(variant(altitudes__step=0.0, formation__d0=1.0))
    assert "60.0 km from route.waypoints[1]" in refusal(variant(route__waypoints=[
        {"east": 500.0, "north": 300.0}, {"east": 40_000.0, "north": 0.0}, {"east": -20_000.0, "north": 0.0}]))
    assert "airspeed_max = 61: outside 5..60 m/s" in refusal(variant(envelope__airspeed_max=61.0))
    assert "gains.K_r = 10.5: above 10" in refusal(variant(gains__K_r=10.5))
    assert "N/M = 3" in refusal(variant(altitudes__step=0.0, transitions__synchronise=False, waiting__M=1))
    assert "6.3 m apart" in refusal(variant(altitudes__step=0.0, transitions__synchronise=False,
                                            team__sysids=list(range(1, 21)), waiting__R0=20.0, waiting__omega0=0.6))


def test_the_limits_themselves_are_flyable():
    assert loads(variant(altitudes__base=10.0)).altitudes.base == 10.0
    assert loads(variant(autopilot__telemetry_timeout=10.0, peers__timeout=30.0)).peers.timeout == 30.0
    assert loads(variant(autopilot__telemetry_timeout=0.2, peers__timeout=0.2)).autopilot.telemetry_timeout == 0.2
    # one layer (no Phase 2 there): d0 = 2 x min_separation is the least
    m = loads(variant(altitudes__step=0.0, formation__d0=16.0, transitions__synchronise=False))
    assert m.formation.d0 == 16.0 and m.altitudes.step == 0.0
    assert loads(variant(route__waypoints=[{"east": 49_000.0, "north": 0.0}])).route.waypoints[0].east == 49_000.0
    assert loads(variant(gains__K_thetadot=1e4)).gains.K_thetadot == 1e4
    assert loads(variant(team__name="Team_2.b-3")).team.name == "Team_2.b-3"
    assert loads(variant(envelope__airspeed_max=60.0)).envelope.airspeed_max == 60.0
    assert loads(variant(envelope__airspeed_min=5.0)).envelope.airspeed_min == 5.0
    m = loads(variant(gains__K_r=10.0, gains__K_rdot=10.0, gains__K_vl_r=10.0, gains__K_vl_v=10.0))
    assert (m.gains.K_r, m.gains.K_rdot, m.gains.K_vl_r, m.gains.K_vl_v) == (10.0, 10.0, 10.0, 10.0)
    assert loads(variant(safety__vertical_margin=2.0)).safety.vertical_margin == 2.0
    assert loads(variant(route__acceptance_radius=1.5)).route.acceptance_radius == 1.5  # V0 x 0.1 s
    # 49.9 km from WP0 to the farthest waypoint, inside the 50 km of the mission area
    assert loads(variant(waiting__wp0={"east": -49_000.0, "north": 0.0})).waiting.wp0.east == -49_000.0
    # one layer, the splay: 20 aircraft on a 30 m circle are 9.4 m apart (> 8 m; a warning, below 16)
    m = loads(variant(altitudes__step=0.0, transitions__synchronise=False, team__sysids=list(range(1, 21)),
                      waiting__R0=30.0, waiting__omega0=0.4))
    assert 2 * m.waiting.R0 * math.sin(math.pi / m.team.n) == pytest.approx(9.39, abs=0.01)
    # M-patterns stay legal where the layers separate the aircraft that share a phase
    assert loads(variant(waiting__M=1)).waiting.M == 1


def test_on_stop_is_loiter_unless_the_mission_says_rtl():
    from onboard.mission import OnStop

    assert load(PAPER).safety.on_stop is OnStop.LOITER
    assert loads(variant(safety__on_stop="rtl")).safety.on_stop is OnStop.RTL
    assert loads(variant(safety__on_stop="loiter")).safety.on_stop is OnStop.LOITER
    # Anything else is one line naming the key, the value and the choices; case counts.
    for bad in ("RTL", "land", ""):
        message = refusal(variant(safety__on_stop=bad))
        assert message == f"<mission>: safety.on_stop = {bad!r}: one of 'loiter', 'rtl'", message
    assert refusal(variant(safety__on_stop=1)) == "<mission>: safety.on_stop = 1: expected a string"


def test_removed_key_is_refused_saying_it_was_removed():
    message = refusal(variant(peers__rate_hz=10.0))
    assert "peers.rate_hz" in message and "no longer used" in message, message
    assert "peers.rate_hz = 8.5" in refusal(variant(peers__rate_hz=8.5))  # the paper's rate, too


def test_keys_kept_are_documented_as_used():
    # envelope.max_climb/max_sink are not commanded but bound the telemetry's vertical speed.
    from onboard.adapters.telemetry import TelemetryFusion

    m = loads(variant(envelope__max_climb=2.0, envelope__max_sink=6.0))
    f = TelemetryFusion(m.origin, 1, envelope=m.envelope)
    assert f.max_vertical == pytest.approx(max(3 * 6.0, 15.0))
    assert f.max_speed == pytest.approx(3 * m.envelope.airspeed_max)


@pytest.mark.parametrize(("changes", "words"), [
    ({"peers__timeout": 10.0}, "peers.timeout"),
    ({"autopilot__telemetry_timeout": 8.0}, "telemetry_timeout"),
    ({"formation__d0": 5.0, "transitions__formation_tol": 1.0}, "formation.d0"),  # 20 m layers, but tight
    ({"gains__K_thetadot": 0.0}, "K_thetadot"),
    ({"envelope__airspeed_max": 16.0}, "V0"),
    ({"origin__lat": 0.0, "origin__lon": 0.0}, "origin = (0, 0)"),
    ({"safety__gain": 1000.0}, "safety.gain = 1000"),  # 0.91 m/s² at 8 m, < 10 % of 9.8
    ({"altitudes__step": 0.0, "transitions__synchronise": False, "team__sysids": list(range(1, 11)),
      "waiting__R0": 20.0, "waiting__omega0": 0.6}, "12.4 m apart"),  # one layer, < 2 x 8 m
])
def test_risky_legal_choices_are_accepted_with_a_warning(changes, words, caplog):
    with caplog.at_level("WARNING", logger="vlswarm.mission"):
        loads(variant(**changes))
    assert words in caplog.text, caplog.text


EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))


def test_there_are_examples():
    assert PAPER in EXAMPLES


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_every_example_loads_without_a_warning(path, caplog):
    with caplog.at_level("WARNING", logger="vlswarm.mission"):
        m = load(path)
    assert caplog.text == ""
    assert m.team.n >= 1 and len(m.route.waypoints) >= 1


def test_a_refused_mission_logs_no_warning(caplog):
    # The operator reads one line: the refusal, not the warnings of the keys before it.
    with caplog.at_level("WARNING", logger="vlswarm.mission"):
        message = refusal(variant(origin__lat=0.0, origin__lon=0.0, peers__timeout=10.0, gains__K_r=11.0))
    assert "gains.K_r" in message
    assert caplog.records == []
