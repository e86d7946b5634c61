"""The (M,N)-potential of Eq. (1) and Theorem 2.1, checked numerically.

Theorem 2.1: with K_m > 0 for m < M and K_M < 0, theta is a global minimum of U^{M,N} iff it is
an (M,N)-pattern (M clusters uniformly spaced on the circle, N/M phases each), and the minimum is
U* = K_M·N/(2M²). The fast gradient (order parameters, O(N·M)) must agree with finite
differences of `potential` and with the naive O(N²·M) double sum.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.law.coordination import (
    harmonics,
    order_parameters,
    pattern_gains,
    pattern_minimum,
    potential,
    potential_gradient,
    potential_gradient_naive,
    potential_naive,
)

TWO_PI = 2.0 * math.pi
PAIRS = [(N, M) for N in range(1, 13) for M in range(1, N + 1) if N % M == 0]


def divisors(N: int) -> list[int]:
    return [M for M in range(1, N + 1) if N % M == 0]


def make_pattern(N: int, M: int, offset: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """An (M,N)-pattern: agent j in cluster j mod M at offset + 2·pi·cluster/M (optionally shuffled)."""
    cluster = np.arange(N) % M
    if rng is not None:
        cluster = rng.permutation(cluster)
    return offset + TWO_PI * cluster / M


def is_pattern(theta: np.ndarray, M: int, tol: float = 1e-4) -> bool:
    """Independent of the module: M clusters 2·pi/M apart (to tol rad), N/M phases in each."""
    th = np.asarray(theta, dtype=float)
    N = th.size
    if N % M:
        return False
    z = np.exp(1j * M * th)
    base = np.angle(z.mean()) / M
    k = (th - base) * M / TWO_PI
    cluster = np.round(k)
    if np.max(np.abs(k - cluster)) * TWO_PI / M > tol:
        return False
    counts = np.bincount(cluster.astype(int) % M, minlength=M)
    return bool(np.all(counts == N // M))


def sign_respecting_gains(M: int, rng: np.random.Generator) -> np.ndarray:
    """Random gains with the signs Theorem 2.1 asks for: K_m > 0 (m < M), K_M < 0."""
    K = rng.uniform(0.2, 3.0, M)
    K[-1] = -rng.uniform(0.2, 3.0)
    return K


def descend(theta: np.ndarray, M: int, K: np.ndarray, steps: int = 600) -> np.ndarray:
    """Plain gradient descent on U with potential_gradient (scipy is not a dependency)."""
    lr = 0.5 / (M * float(np.max(np.abs(K))))
    th = np.array(theta, dtype=float)
    for _ in range(steps):
        g = potential_gradient(th, M, K)
        if np.max(np.abs(g)) < 1e-9:
            break
        th -= lr * g
    return th


# ---------------------------------------------------------------------------------------------
# Theorem 2.1


def test_pattern_gains_have_the_signs_of_theorem_2_1():
    for M in range(1, 13):
        K = pattern_gains(M, magnitude=2.5)
        assert K.shape == (M,)
        assert np.all(K[:-1] > 0) and K[-1] < 0
        assert np.all(np.abs(K) == 2.5)
    with pytest.raises(ValueError):
        pattern_gains(0)


def test_pattern_minimum_is_K_M_N_over_2M2():
    assert pattern_minimum(12, 4, [1.0, 1.0, 1.0, -3.0]) == pytest.approx(-3.0 * 12 / 32)
    assert pattern_minimum(3, 3, pattern_gains(3)) == pytest.approx(-1.0 / 6.0)
    assert pattern_minimum(5, 1, pattern_gains(1)) == pytest.approx(-2.5)


@pytest.mark.parametrize(("N", "M"), PAIRS)
def test_patterns_attain_the_minimum_and_are_critical(N, M):
    """Every (M,N)-pattern, rotated and with agents permuted, has U = U* and a zero gradient."""
    rng = np.random.default_rng(1000 * N + M)
    for K in (pattern_gains(M), sign_respecting_gains(M, rng)):
        U_star = pattern_minimum(N, M, K)
        scale = float(np.sum(np.abs(K))) * N
        for _ in range(5):
            th = make_pattern(N, M, offset=rng.uniform(-10.0, 10.0), rng=rng)
            assert is_pattern(th, M)
            assert potential(th, M, K) == pytest.approx(U_star, abs=1e-12 * scale)
            assert np.max(np.abs(potential_gradient(th, M, K))) < 1e-12 * scale
            # the order parameters of a pattern: p_m = 0 for m < M, |p_M| = 1
            p = order_parameters(th, M)
            assert np.all(np.abs(p[:-1]) < 1e-12) and abs(abs(p[-1]) - 1.0) < 1e-12


@pytest.mark.parametrize(("N", "M"), PAIRS)
def test_random_and_optimised_searches_never_go_below_U_star(N, M):
    """Random phases, perturbed patterns and local optima from random starts: U >= U* always;
    the best optimum reaches U*, and every optimum that reaches U* is an (M,N)-pattern."""
    rng = np.random.default_rng(7 * N + M)
    K = pattern_gains(M)
    U_star = pattern_minimum(N, M, K)
    tol = 1e-9

    # random search
    values = [potential(rng.uniform(0.0, TWO_PI, N), M, K) for _ in range(200)]
    assert min(values) >= U_star - tol

    # perturbed patterns: strictly above U* once the rotation component is removed
    if N > 1:
        for _ in range(20):
            th0 = make_pattern(N, M, offset=rng.uniform(0, TWO_PI), rng=rng)
            delta = rng.normal(size=N)
            delta -= delta.mean()  # no steady rotation: the only flat direction of the minimum
            delta *= 1e-3 / np.linalg.norm(delta)
            assert potential(th0 + delta, M, K) - U_star > 1e-9

    # local optimisation from random starts
    best = math.inf
    for _ in range(8):
        th = descend(rng.uniform(0.0, TWO_PI, N), M, K)
        U = potential(th, M, K)
        assert U - U_star >= -tol
        if U - U_star < 1e-9:
            assert is_pattern(th, M), (N, M, th)
        best = min(best, U)
    assert best - U_star < 1e-9


@pytest.mark.parametrize(("N", "M"), [(6, 2), (8, 4), (12, 3), (12, 6), (9, 9)])
def test_sign_respecting_gains_share_the_minimum(N, M):
    """Theorem 2.1 holds for any gains with the right signs, not only pattern_gains."""
    rng = np.random.default_rng(N * M)
    for _ in range(3):
        K = sign_respecting_gains(M, rng)
        U_star = pattern_minimum(N, M, K)
        assert min(potential(rng.uniform(0, TWO_PI, N), M, K) for _ in range(100)) >= U_star - 1e-9
        best = min(potential(descend(rng.uniform(0, TWO_PI, N), M, K), M, K) for _ in range(6))
        assert best >= U_star - 1e-9
        assert best - U_star < 1e-9


def test_a_non_pattern_is_not_a_global_minimum():
    """Unequal antipodal clusters (4 + 2 of N = 6, M = 2) are critical, but above U*."""
    K = pattern_gains(2)
    th = np.array([0.0, 0.0, 0.0, 0.0, math.pi, math.pi])
    assert not is_pattern(th, 2)
    assert np.max(np.abs(potential_gradient(th, 2, K))) < 1e-12
    # p_1 = 1/3, |p_2| = 1: U = N/2·(1/9) - N/8 = U* + 1/3
    assert potential(th, 2, K) - pattern_minimum(6, 2, K) == pytest.approx(1.0 / 3.0, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# potential / potential_gradient against finite differences and the naive double sums


@st.composite
def problems(draw, max_n: int = 24):
    N = draw(st.integers(1, max_n))
    M = draw(st.sampled_from(divisors(N)))
    K = np.array(draw(st.lists(st.floats(-5.0, 5.0), min_size=M, max_size=M)))
    theta = np.array(draw(st.lists(st.floats(-20.0, 20.0), min_size=N, max_size=N)))
    return N, M, K, theta


BOUNDED = settings(max_examples=60, deadline=None)


@BOUNDED
@given(problems())
def test_potential_equals_the_double_sum(problem):
    N, M, K, theta = problem
    scale = 1.0 + float(np.sum(np.abs(K))) * N
    assert potential(theta, M, K) == pytest.approx(potential_naive(theta, M, K), abs=1e-12 * scale)


@BOUNDED
@given(problems())
def test_gradient_equals_the_double_sum(problem):
    N, M, K, theta = problem
    scale = 1.0 + float(np.sum(np.abs(K)))
    g = potential_gradient(theta, M, K)
    assert g.shape == (N,)
    np.testing.assert_allclose(g, potential_gradient_naive(theta, M, K), rtol=0, atol=1e-12 * scale)


@BOUNDED
@given(problems(max_n=16))
def test_gradient_equals_central_differences(problem):
    N, M, K, theta = problem
    h = 1e-6
    fd = np.empty(N)
    for k in range(N):
        e = np.zeros(N)
        e[k] = h
        fd[k] = (potential(theta + e, M, K) - potential(theta - e, M, K)) / (2 * h)
    scale = 1.0 + float(np.sum(np.abs(K))) * N
    np.testing.assert_allclose(potential_gradient(theta, M, K), fd, rtol=0, atol=1e-7 * scale)


@BOUNDED
@given(problems(), st.floats(-10.0, 10.0), st.randoms(use_true_random=False))
def test_potential_is_invariant_under_rotation_and_permutation(problem, shift, rnd):
    N, M, K, theta = problem
    perm = list(range(N))
    rnd.shuffle(perm)
    scale = 1.0 + float(np.sum(np.abs(K))) * N
    U = potential(theta, M, K)
    assert potential(theta + shift, M, K) == pytest.approx(U, abs=1e-11 * scale)
    assert potential(theta[perm], M, K) == pytest.approx(U, abs=1e-11 * scale)
    # the gradient of a rotation-invariant function sums to zero (no net torque)
    assert abs(float(np.sum(potential_gradient(theta, M, K)))) < 1e-11 * scale


def test_wrong_number_of_gains_is_refused():
    with pytest.raises(ValueError):
        potential(np.zeros(4), 2, [1.0])
    with pytest.raises(ValueError):
        potential_gradient(np.zeros(4), 2, [1.0, 1.0, 1.0])


@pytest.mark.parametrize("N,M", [(1, 1), (3, 3), (16, 16), (17, 16), (40, 40), (100, 100), (100, 1), (300, 300)])
def test_harmonics_and_order_parameters_equal_the_exponentials(N, M):
    """Both paths (exponentials for small M·N, products beyond) give exp(i·m·theta_j) and p_m."""
    theta = np.random.default_rng(N * 1000 + M).uniform(-20.0, 20.0, N)
    E = np.exp(1j * np.outer(np.arange(1, M + 1), theta))
    np.testing.assert_allclose(harmonics(theta, M), E, rtol=0, atol=1e-12)
    np.testing.assert_allclose(order_parameters(theta, M), E.mean(axis=1), rtol=0, atol=1e-12)
    K = pattern_gains(M)
    p = order_parameters(theta, M)
    assert potential(theta, M, K, p=p) == potential(theta, M, K)
    assert potential(theta, M, K) == pytest.approx(potential_naive(theta, M, K), abs=1e-10 * N)


def test_pattern_gains_are_a_fresh_array_each_call():
    """The gains are cached, but a caller may still modify what it was given."""
    K = pattern_gains(4, 2.0)
    K[:] = 0.0
    np.testing.assert_array_equal(pattern_gains(4, 2.0), [2.0, 2.0, 2.0, -2.0])
