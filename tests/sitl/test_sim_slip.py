"""ArduPlane's sideslip in rolls, on the lockstep simulator: without the velocity filter the laws'
velocity feedback rings with it (as on ArduPlane SITL, docs/design.md), with it the formation holds."""

from __future__ import annotations

import dataclasses

import numpy as np
from support import PAPER

from onboard.mission import load
from sitl.sim import SimConfig, simulate


def _fly(tau: float) -> tuple[dict, np.ndarray]:
    m = load(PAPER)
    m = dataclasses.replace(m, autopilot=dataclasses.replace(m.autopilot, velocity_filter_s=tau))
    rec = simulate(m, SimConfig(n=3, seed=0, airframe="slip", max_time=900.0))
    return rec.report(), np.array(rec.ticks, dtype=float)


def _roll_swing(ticks: np.ndarray, phase: int) -> float:
    """sd of agent 1's commanded roll above 0.7 Hz (less its 1.5 s running mean), deg."""
    s = ticks[(ticks[:, 1] == 1) & (ticks[:, 2] == phase), 25]
    return float(np.std(s - np.convolve(s, np.ones(15) / 15, mode="same")))


def test_the_velocity_filter_holds_the_formation_on_a_slipping_airframe():
    assert load(PAPER).autopilot.velocity_filter_s == 0.3
    raw, raw_ticks = _fly(0.0)
    rep, ticks = _fly(0.3)
    # Measured on this code: p95 8.45 m unfiltered, 0.17 m filtered (seed 0).
    assert raw["formation"]["pair_error_m"]["p95"] >= 3.0
    assert rep["completed"]
    assert rep["formation"]["pair_error_m"]["p95"] <= 0.5
    assert _roll_swing(ticks, 4) <= 0.6 * _roll_swing(raw_ticks, 4)
