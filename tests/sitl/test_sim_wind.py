"""The mission of Section III in a 5 m/s wind with 1.5 m of GPS noise, judged from the true positions.

The paper's V0 = 15 m/s puts the downwind leg at AIRSPEED_MIN in this wind: the core must
estimate the wind, fly its air velocity, and choose the nominal ground speed for the envelope.

Flown on the ideal airframe: holding a ground speed round a 60 m circle in 5 m/s of wind
asks the airspeed to swing +-5 m/s every half circle (1.4 m/s² at the peak), and ArduPlane's
TECS slows the aircraft by about 0.5 m/s² (sitl.model, fitted to ArduPlane SITL): on that
airframe the circle swells downwind and Phase 1 never settles. That limit is open (README).
"""

from __future__ import annotations

import pytest
from support import PAPER

from onboard.mission import load
from sitl.sim import SimConfig, simulate


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


@pytest.mark.parametrize("direction", [90.0, 200.0])
def test_paper_mission_in_wind_with_gps_noise(mission, direction):
    rec = simulate(mission, SimConfig(n=3, seed=0, gps_noise=1.5, wind=(5.0, direction), airframe="ideal"))
    rep = rec.report()
    assert rep["completed"], rep["transitions"]
    tr = rep["transitions"]
    assert tr["1"] < tr["2"] < tr["3"] < tr["4"]
    for h in rec.phases.values():
        assert [p for p, _ in h] == [0, 1, 2, 3, 4]
    assert rep["formation"]["pair_error_m"]["p95"] <= 2.0
    assert rep["min_separation_m"] >= mission.safety.min_separation
    # Every GUIDED setpoint was one ArduPlane accepts (no FAILED airspeed, no DENIED heading).
    assert not [k for k in rep["bus"] if k.startswith(("nack_43000", "nack_43002"))]
