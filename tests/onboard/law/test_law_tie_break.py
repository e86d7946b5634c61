"""coordination.tie_break: agents exactly in phase are told apart, patterns are left alone."""

from __future__ import annotations

import math

import numpy as np

from onboard.law import coordination as co


def test_a_stacked_pair_is_pushed_apart_and_a_pattern_is_untouched():
    K = co.pattern_gains(2)
    theta = np.array([0.3, 0.3])
    assert np.all(np.abs(co.potential_gradient(theta, 2, K)) < 1e-12)  # no direction of its own
    tb = co.tie_break(theta, [0, 1], 1.0)
    assert tb[0] < 0.0 < tb[1] and tb[0] == -tb[1]  # the earlier one ahead (dU down), the later back
    assert math.isclose(abs(tb[0]), 0.1)
    # Beyond TIE_EPS nothing at all: an (M, N)-pattern and agents 3 degrees apart keep their laws.
    for th in (np.array([0.0, math.pi]), np.array([0.0, co.TIE_EPS + 1e-9])):
        assert np.all(co.tie_break(th, [0, 1], 1.0) == 0.0)
    # Linear fade to 0 at TIE_EPS: continuous.
    half = co.tie_break(np.array([0.0, 0.5 * co.TIE_EPS]), [0, 1], 1.0)
    np.testing.assert_allclose(np.abs(half), 0.05)


def test_two_identical_agents_are_separated_by_the_core():
    theta = np.array([0.5 * math.pi, 0.5 * math.pi])  # both 60 m north of the VL
    a = [co.tie_break_acceleration(60.0, theta, k, 1.0, 39.0) for k in (0, 1)]
    # Tangent at theta = 90 deg is -x: the first is pushed along it, the second against it, by
    # K_theta·0.1/r = 0.065 m/s².
    np.testing.assert_allclose(a[0], [-0.065, 0.0], atol=1e-12)
    np.testing.assert_allclose(a[1], [0.065, 0.0], atol=1e-12)
    # At the VL itself (r -> 0) the push fades out, as u_theta does.
    assert np.hypot(*co.tie_break_acceleration(1e-3, theta, 0, 1.0, 39.0)) < 1e-2
    assert np.all(co.tie_break_acceleration(60.0, np.array([0.0, math.pi]), 0, 1.0, 39.0) == 0.0)
