"""A team of one or two, the mission area, and the settings that go with them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import PAPER

from onboard.agent.phases import Phase, PhaseManager
from onboard.law import coordination as co
from onboard.law.anticollision import avoidance_acceleration
from onboard.law.guidance import mission_area, turn_radius
from onboard.mission import MissionError, load, loads


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


def test_a_team_of_one_flies_the_vl_acceleration_with_no_pull_at_r_0(mission):
    g = mission.gains
    A = np.array([0.7, -1.2])
    for constraint in (None, (0, math.pi / 2)):
        acc = co.accelerations(np.zeros((1, 2)), np.array([[15.0, 0.0]]), [0.0, 0.0], [15.0, 0.0], A,
                               M=1, K=co.pattern_gains(1), r0=0.0, omega0=0.0, gains=g,
                               constraint=constraint, simplified=True)[0]
        # Before: atan2(0, 0) = 0 and the constraint's K_thetad/R_MIN = 39 m/s² northwards.
        np.testing.assert_allclose(acc, A, atol=1e-12)
    # Continuous at r -> 0: a millimetre off the VL, the pull is a thousandth of K_thetad.
    acc = co.accelerations(np.array([[1e-3, 0.0]]), np.array([[15.0, 0.0]]), [0.0, 0.0], [15.0, 0.0], A,
                           M=1, K=co.pattern_gains(1), r0=0.0, omega0=0.0, gains=g,
                           constraint=(0, math.pi / 2), simplified=True)[0]
    assert np.hypot(*(acc - A)) <= 1.01e-3 * g.K_thetad  # and K_r·1 mm radially
    assert np.all(np.isfinite(acc))


def test_the_law_is_unchanged_beyond_r_min(mission):
    X = np.array([[30.0, 5.0], [-20.0, 10.0]])
    V = np.array([[1.0, 14.0], [-3.0, -12.0]])
    for r0, omega0 in ((60.0, 0.25), (15.0, 0.0)):
        a = co.accelerations(X, V, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], M=2, K=co.pattern_gains(2), r0=r0,
                             omega0=omega0, gains=mission.gains, constraint=(0, 1.0))
        b = co.accelerations(X, V, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], M=2, K=co.pattern_gains(2), r0=r0,
                             omega0=omega0, gains=mission.gains, constraint=(0, 1.0), agents=[1])
        assert np.all(np.isfinite(a))
        np.testing.assert_array_equal(a[1], b[0])


def test_table_i_for_a_team_of_one(mission):
    pm = PhaseManager(mission, 3)
    wps = mission.route.waypoints
    pm.phase = Phase.FORMATION
    s = pm.setting([3])
    assert (s.vl, s.r0, s.constraint, s.holding, s.center) == ("beacon", mission.waiting.R0, None, False, None)
    assert pm.setting([2, 3]).constraint == (2, mission.formation.theta_d)  # N = 2 keeps Cor. 2.4
    assert pm.setting([2, 3]).r0 == pytest.approx(15.0)
    pm.phase = Phase.MISSION
    s = pm.setting([3])
    assert (s.vl, s.vl_motion, s.r0, s.constraint) == ("centroid", "waypoints", 0.0, None)
    pm.wp_index = len(wps)  # route flown: the last waypoint's circle by the Phase 1 law
    s = pm.setting([3])
    assert (s.vl, s.center, s.r0) == ("beacon", wps[-1].as_tuple(), mission.waiting.R0)


def test_hold_stops_the_mission_where_it_is(mission):
    import dataclasses
    m = dataclasses.replace(mission, safety=dataclasses.replace(mission.safety, lone="hold"))
    pm = PhaseManager(m, 3)
    for phase in (Phase.TRANSITION, Phase.FORMATION):
        pm.phase = phase
        s = pm.setting([3])
        assert (s.vl, s.center, s.holding) == ("beacon", None, True)
    pm.phase, pm.wp_index = Phase.MISSION, 1
    s = pm.setting([3])
    assert (s.center, s.holding) == (m.route.waypoints[1].as_tuple(), True)
    assert not pm.setting([2, 3]).holding


def test_mission_keys_of_safety():
    text = PAPER.read_text()
    with pytest.raises(MissionError, match=r"safety\.lone = 'away': one of 'route', 'hold'"):
        loads(text.replace('lone = "route"', 'lone = "away"'))
    with pytest.raises(MissionError, match=r"safety\.lone = 3: expected a string"):
        loads(text.replace('lone = "route"', "lone = 3"))
    with pytest.raises(MissionError, match=r"safety\.vertical_margin = 0\.0: must be positive"):
        loads(text.replace("vertical_margin = 10.0", "vertical_margin = 0.0"))
    with pytest.raises(MissionError, match=r"safety\.horizon_s = -1\.0"):
        loads(text.replace("horizon_s = 5.0", "horizon_s = -1.0"))
    flat = text.replace("step = 20.0", "step = 5.0")
    with pytest.raises(MissionError, match=r"altitudes.step = 5: below safety.vertical_margin = 10.*"
                                           r"transitions.synchronise = false"):
        loads(flat)
    assert not loads(flat.replace("[transitions]\n", "[transitions]\nsynchronise = false\n")).transitions.synchronise
    # One aircraft has no one to collide with: one layer is fine.
    assert loads(flat.replace("sysids = [1, 2, 3]", "sysids = [1]")).team.n == 1


def test_the_mission_area_of_the_paper(mission):
    a = mission_area(mission)
    r0 = mission.formation_radius(3)
    w = mission.waiting
    c = np.array(w.center.as_tuple())
    pts = np.array([
        c,  # inside the waiting disc
        c + np.array([0.0, w.R0 + r0 + 40.0]),  # 40 m north of it
        [700.0, 150.0],  # on the leg WP1 -> WP2
        [700.0 + 30.0 * 0.6, 150.0 + 30.0 * 0.8],  # 30 m off that leg, across it
        [900.0 + w.R0 + r0 + 25.0, 0.0],  # 25 m beyond WP2's circle
        [-5000.0, 20000.0],  # 21 km away (the lone survivor of the issue)
    ])
    d = a.distance(pts)
    np.testing.assert_allclose(d[:5], [0.0, 40.0, 0.0, 30.0 - r0, 25.0], atol=1e-9)
    assert d[5] > 19000.0
    assert turn_radius(22.0, mission.envelope.max_lateral_accel) == pytest.approx(22.0**2 / 9.80665, abs=1e-3)  # 45 deg


def test_head_on_both_turn_right():
    # East-bound at the origin, west-bound 100 m ahead on the same line and layer.
    a = avoidance_acceleration([0.0, 0.0, 60.0], [[100.0, 0.0, 61.0]], 15.0, 3000.0, vertical_margin=10.0,
                               own_vel=[15.0, 0.0, 0.0], others_vel=[[-15.0, 0.0, 0.0]], horizon=5.0)
    b = avoidance_acceleration([100.0, 0.0, 61.0], [[0.0, 0.0, 60.0]], 15.0, 3000.0, vertical_margin=10.0,
                               own_vel=[-15.0, 0.0, 0.0], others_vel=[[15.0, 0.0, 0.0]], horizon=5.0)
    assert a[1] < -100.0 and b[1] > 100.0  # right of east is south, right of west is north
    np.testing.assert_allclose(a, -b, rtol=1e-12)
    # Drawing apart, or beyond the horizon (200 m at 30 m/s is 6.7 s away): no push.
    for other, vel in (([-100.0, 0.0, 60.0], [-15.0, 0.0, 0.0]), ([200.0, 0.0, 60.0], [-15.0, 0.0, 0.0])):
        np.testing.assert_array_equal(
            avoidance_acceleration([0.0, 0.0, 60.0], [other], 15.0, 3000.0, vertical_margin=10.0,
                                   own_vel=[15.0, 0.0, 0.0], others_vel=[vel], horizon=5.0), [0.0, 0.0])
