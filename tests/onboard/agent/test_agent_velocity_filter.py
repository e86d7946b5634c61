"""autopilot.velocity_filter_s: the laws fly a low-passed velocity, the peers are told the same one."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from support import PAPER

from onboard.agent.core import AgentCore
from onboard.agent.interface import OwnState
from onboard.agent.phases import Phase
from onboard.mission import MissionError, load, loads

W_SWING = 4.6  # rad/s: ArduPlane SITL's lateral velocity swing after a roll (docs/design.md)


def fly(tau: float, vel_of) -> list[tuple[float, float, float]]:
    """Tick.vel of a core in Phase 1 fed 30 s of 10 Hz telemetry with velocity ``vel_of(t)``."""
    m = load(PAPER)
    m = replace(m, autopilot=replace(m.autopilot, velocity_filter_s=tau))
    core = AgentCore(m, 1)
    core.manager.phase = Phase.WAIT
    out = []
    for i in range(300):
        t = 1000.0 + 0.1 * i
        own = OwnState(t=t, pos=(0.0, 140.0, m.altitude_of(1)), vel=vel_of(t), airspeed=15.0, mode=15, armed=True)
        tick = core.step(t, own, [])
        assert tick.vel is not None
        out.append(tick.vel)
    return out


def swing(t: float) -> tuple[float, float, float]:
    return (1.3 * math.sin(W_SWING * t), 15.0, 0.0)


def test_off_the_laws_see_the_telemetry_as_it_is():
    seen = np.array(fly(0.0, swing))
    raw = np.array([swing(1000.0 + 0.1 * i) for i in range(300)])
    np.testing.assert_array_equal(seen, raw)


def test_the_swing_is_cut_and_a_steady_velocity_is_kept():
    tau = 0.3
    seen = np.array(fly(tau, swing))[100:]
    # A first order at 4.6 rad/s keeps 1/sqrt(1 + (w·tau)²) = 0.59 of the swing.
    amp = 0.5 * (seen[:, 0].max() - seen[:, 0].min())
    assert amp <= 0.65 * 1.3
    assert abs(seen[:, 0].mean()) < 0.1
    np.testing.assert_allclose(seen[:, 1], 15.0, atol=1e-9)


def test_a_step_is_followed_within_a_second():
    tau = 0.3

    def step(t: float) -> tuple[float, float, float]:
        return (0.0, 15.0 if t < 1010.0 else 17.0, 0.0)

    seen = np.array(fly(tau, step))
    k = 100  # t = 1010: the step
    assert seen[k, 1] < 16.0  # not at once
    assert abs(seen[k + 10, 1] - 17.0) < 0.05 * 2.0  # 1 s = 3.3 tau later


def test_out_of_range_is_refused_by_name():
    text = PAPER.read_text().replace("velocity_filter_s = 0.3", "velocity_filter_s = -1", 1)
    with pytest.raises(MissionError, match="velocity_filter_s"):
        loads(text)
