"""Lone survivors, small teams and the anti-collision on the lockstep simulator.

Judged from the true positions: the mission area (onboard.law.guidance.mission_area) bounds every
aircraft's excursion, and the horizontal separation of aircraft sharing a layer stays at
safety.min_separation.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from support import PAPER

from onboard.agent.interface import guided_command
from onboard.law.anticollision import avoidance_acceleration
from onboard.law.commands import acceleration_to_command
from onboard.mission import load, loads
from protocol.ardupilot import PlaneMode
from sitl.autopilot import Autopilot
from sitl.sim import SimConfig, simulate

MARGIN = 10.0  # m beyond the turn radius at the envelope's maximum airspeed (49.3 m here)
BOUND = 60.0  # m: that turn radius plus MARGIN, rounded up; the tests hold every excursion to it


def kill_at(phase: int) -> float:
    """30 s into ``phase`` of the undisturbed seed-0 paper mission (or mid-phase if shorter); the
    reference flight is simulated once, when a test first asks, not at collection."""
    return _kill_times()[phase]


@functools.cache
def _kill_times() -> dict[int, float]:
    rep = simulate(load(PAPER), SimConfig(n=3, seed=0)).report()
    tr = {int(k): v for k, v in rep["transitions"].items()}
    ends = {1: tr[2], 2: tr[3], 3: tr[4], 4: rep["sim_s"] - 20.0}
    return {p: min(tr[p] + 30.0, 0.5 * (tr[p] + ends[p])) for p in (1, 2, 3, 4)}


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


def _with(mission, **safety):
    return dataclasses.replace(mission, safety=dataclasses.replace(mission.safety, **safety))


def _phase_at(rec, sysid: int, t: float) -> int:
    return [p for p, pt in rec.phases[sysid] if pt <= t][-1]


@pytest.mark.parametrize("phase", [1, 2, 3, 4])
@pytest.mark.parametrize("survivors", [1, 2])
def test_survivors_fly_on_and_stay_in_the_mission_area(mission, phase, survivors):
    t = kill_at(phase)
    kills = tuple((s, t) for s in (1, 2)[: 3 - survivors])
    rec = simulate(mission, SimConfig(n=3, seed=0, kills=kills, max_time=1200.0))
    rep = rec.report()
    assert _phase_at(rec, 3, t) == phase
    assert rep["completed"], rep["transitions"]
    assert rec.ticks[-1][21] == survivors  # the survivors fly as a team of N
    ex = rep["excursion_m"]
    assert ex["max_m"] <= ex["turn_radius_m"] + MARGIN
    assert ex["max_m"] <= BOUND
    assert rep["min_separation_m"] >= mission.safety.min_separation


def test_a_lone_survivor_circles_the_last_waypoint_in_the_area(mission):
    rec = simulate(mission, SimConfig(n=3, seed=0, kills=((1, kill_at(4)), (2, kill_at(4))), tail_s=300.0))
    rep = rec.report()
    assert rep["completed"] and rep["sim_s"] >= kill_at(4) + 300.0
    t, P = rec.positions()
    wp = np.array(mission.route.waypoints[-1].as_tuple())
    r = np.hypot(*(P[t >= rep["sim_s"] - 200.0, 2, :2] - wp).T)
    assert np.all(np.abs(r - mission.waiting.R0) <= 5.0)  # on the last waypoint's circle
    assert rep["excursion_m"]["max_m"] <= BOUND


def test_a_team_circling_the_last_waypoint_stays_in_the_area(mission):
    # The VL's old end-of-route guidance wandered 122 m outside for as long as the team circled.
    rep = simulate(mission, SimConfig(n=3, seed=0, tail_s=300.0)).report()
    assert rep["completed"]
    assert rep["excursion_m"]["max_m"] <= BOUND
    # 0.65 m measured: the fitted airframe slips in every roll (sitl/model.py); 0.31 without it.
    assert rep["formation"]["pair_error_m"]["p95"] <= 1.0


@pytest.mark.parametrize("phase", [2, 3, 4])
def test_a_lone_survivor_that_holds_circles_and_ends_there(mission, phase):
    m = _with(mission, lone="hold")
    t = kill_at(phase)
    rec = simulate(m, SimConfig(n=3, seed=0, kills=((1, t), (2, t)), max_time=1200.0))
    rep = rec.report()
    assert not rep["completed"] and rep["held"]
    assert max(p for p, _ in rec.phases[3]) == phase  # it went no further
    assert rep["excursion_m"]["max_m"] <= BOUND
    t_end, P = rec.positions()
    w = mission.waiting
    centre = w.center.as_tuple() if phase < 4 else mission.route.waypoints[0].as_tuple()
    r = np.hypot(*(P[t_end >= rep["sim_s"] - 60.0, 2, :2] - np.array(centre)).T)
    assert np.all(np.abs(r - w.R0) <= 5.0)


def test_one_layer_keeps_the_horizontal_separation(mission):
    text = PAPER.read_text().replace("step = 20.0", "step = 0.0")
    with pytest.raises(ValueError, match=r"altitudes\.step = 0: below safety\.vertical_margin = 10"):
        loads(text)
    m = loads(text.replace("[transitions]\n", "[transitions]\nsynchronise = false\n"))
    rep = simulate(m, SimConfig(n=3, seed=0)).report()
    assert rep["completed"]
    assert rep["min_separation_horizontal_m"] >= m.safety.min_separation  # measured 25.1 m
    assert rep["excursion_m"]["max_m"] <= BOUND


def test_the_report_gives_3d_and_horizontal_separations(mission):
    rep = simulate(mission, SimConfig(n=3, seed=1)).report()
    # 20 m layers: the 3-D figure is the layer step; the horizontal one counts only pairs within
    # 10 m of altitude (in the climb from the field, 40 m apart).
    assert 15.0 <= rep["min_separation_m"] <= 21.0  # 20 m layers; TECS trades 2-4 m of height for speed
    assert rep["min_separation_horizontal_m"] >= 20.0


# ---------------------------------------------------------------------------------------------
# Two aircraft on a collision course, on one layer, in the stub's GUIDED


def _fly(m, starts, targets, headings, T: float = 40.0) -> float:
    """Least horizontal distance of two stub aircraft each flying at V0 to its target,
    with the core's anti-collision added; every command through the GUIDED conversion."""
    o, sf = m.origin, m.safety
    aps = []
    for i, ((e, n), h) in enumerate(zip(starts, headings, strict=True)):
        ap = Autopilot(i + 1, (o.lat, o.lon, o.alt), heading_deg=h, offset_ne=(n, e), settle_s=0.0,
                       arm_delay_s=0.0, params={"AIRSPEED_CRUISE": m.V0})
        s = ap.model.state
        s.on_ground, s.alt, s.airspeed = False, o.alt + 60.0, m.V0
        ap.model.cmd.throttle, ap.model.cmd.airspeed = True, m.V0
        ap.armed = True
        ap.advance_to(0.0)
        assert ap.set_mode(int(PlaneMode.GUIDED), 0.0) == 0
        aps.append(ap)
    best = math.inf
    for k in range(1, int(T / 0.1) + 1):
        now = k * 0.1
        states = []
        for ap in aps:
            ap.advance_to(now)
            n, e, alt = ap.estimate_local()
            vn, ve, vu = ap.model.ground_velocity
            states.append((np.array([e, n, alt - o.alt]), np.array([ve, vn, vu]), ap.model.state.airspeed))
        P = np.array([s[0] for s in states])
        best = min(best, float(np.hypot(*(P[0, :2] - P[1, :2]))))
        for i, ap in enumerate(aps):
            p, v, airspeed = states[i]
            j = 1 - i
            d = np.asarray(targets[i], dtype=float) - p[:2]
            acc = 0.5 * (m.V0 * d / np.hypot(*d) - v[:2])
            acc = acc + avoidance_acceleration(p, P[j:j + 1], sf.radius, sf.gain, vertical_margin=sf.vertical_margin,
                                               own_vel=v, others_vel=states[j][1][None, :], horizon=sf.horizon_s)
            cmd = acceleration_to_command(acc, v, airspeed, 60.0, m.envelope, m.autopilot)
            for kind in ("airspeed", "altitude"):  # and the turn by forced roll, as the core asks
                c = guided_command(kind, cmd)
                ap.handle_command(c.command, c.params, is_int=c.is_int, frame=c.frame, now=now)
            ap.force_roll(cmd.roll)
    return best


CROSSINGS = {
    "head-on": ([(0, 0), (0, 400)], [(0, 800), (0, -400)], [0, 180]),
    "crossing at 90 deg": ([(-200, 0), (0, -200)], [(450, 0), (0, 450)], [90, 0]),
    "crossing at 45 deg": ([(-141, -141), (0, -200)], [(400, 400), (0, 450)], [45, 0]),
}


@pytest.mark.parametrize("name", list(CROSSINGS))
def test_crossing_aircraft_keep_the_minimum_separation(mission, name):
    starts, targets, headings = CROSSINGS[name]
    assert _fly(mission, starts, targets, headings) >= mission.safety.min_separation
