"""The control laws of Section II (Theorems 2.2, 2.3, Corollaries 2.4, 2.5), anti-collision and the
acceleration -> GUIDED command conversion, checked numerically.

Agents are double integrators X'' = law; the VL is fixed at the origin unless stated. Gains and
the limit cycle (r0 = 3, omega0 = 0.5) are chosen so that the whole transient stays well outside
R_MIN, where the module's polar frame is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.law.anticollision import avoidance_acceleration
from onboard.law.commands import CommandBudget, GuidedCommand, acceleration_to_command, compass_deg
from onboard.law.coordination import (
    R_MIN,
    PlainGains,
    accelerations,
    centre_of_mass,
    law3,
    law9,
    law11,
    law14,
    law_flight,
    lyapunov,
    order_parameters,
    pattern_gains,
    pattern_minimum,
    phase_spread,
    polar,
    potential,
    potential_gradient,
    potential_gradient_naive,
)
from onboard.mission import AutopilotSettings, Envelope, G

GAINS = PlainGains(K_r=1.0, K_rdot=2.0, K_rtheta=0.5, K_theta=1.0, K_thetadot=1.0, K_thetad=0.7)
# For the linearisation every gain distinct, so that each entry of F (7) is identified.
JGAINS = PlainGains(K_r=1.0, K_rdot=2.0, K_rtheta=0.5, K_theta=1.5, K_thetadot=0.8, K_thetad=0.7)
R0, W0 = 3.0, 0.5
Z2 = np.zeros(2)
ROT90 = np.array([[0.0, -1.0], [1.0, 0.0]])  # J: rotation by +90 degrees


def unit(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """e_r and e_theta of Eq. (3), shape (N, 2)."""
    return np.stack([np.cos(th), np.sin(th)], 1), np.stack([-np.sin(th), np.cos(th)], 1)


def on_circle(theta: np.ndarray, r: float = R0, omega: float = W0) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities of agents on the limit cycle (4) about the origin."""
    er, et = unit(theta)
    return r * er, r * omega * et


def pattern(N: int, M: int, offset: float = 0.3) -> np.ndarray:
    return offset + 2.0 * math.pi * (np.arange(N) % M) / M


# ---------------------------------------------------------------------------------------------
# The laws as printed in the paper, written independently of the module


def reference_law(X, V, X_vl, V_vl, A_vl, *, M, K, r0, omega0, gains, constraint=None, simplified=False):
    """Eq. (3)/(11) (and Section IV-B when simplified) from the formulas, with the naive gradient."""
    rel = np.asarray(X, float) - X_vl
    vrel = np.asarray(V, float) - V_vl
    r = np.hypot(rel[:, 0], rel[:, 1])
    th = np.arctan2(rel[:, 1], rel[:, 0])
    er, et = unit(th)
    r_dot = np.sum(vrel * er, axis=1)
    th_dot = np.sum(vrel * et, axis=1) / r
    dU = potential_gradient_naive(th, M, K)
    g = gains
    if simplified:
        u_r = -g.K_r * (r - r0) - g.K_rdot * r_dot - np.hypot(V[:, 0], V[:, 1]) * omega0
        u_th = -(g.K_theta * dU + g.K_thetadot * (th_dot - omega0)) / r
    else:
        u_r = -g.K_r * (r - r0) - g.K_rdot * r_dot - g.K_rtheta * r * (th_dot - omega0) ** 2 - r * th_dot**2
        u_th = (
            -(g.K_theta * dU + g.K_thetadot * (th_dot - omega0)) / r
            - (1 - g.K_rtheta) * r_dot * (th_dot - omega0)
            + 2 * r_dot * th_dot
        )
    if constraint is not None:
        j, theta_d = constraint
        u_th[j] -= g.K_thetad * math.sin(th[j] - theta_d) / r[j]
    return u_r[:, None] * er + u_th[:, None] * et + A_vl


def random_team(rng: np.random.Generator, N: int, com: bool = False):
    """A random team whose members are all at least 1.5 m from the VL (the origin-shifted X_vl),
    or from their centre of mass when ``com``."""
    while True:
        X_vl = rng.normal(0, 50, 2)
        V_vl = rng.normal(0, 3, 2)
        r = rng.uniform(1.5, 8.0, N)
        th = rng.uniform(-math.pi, math.pi, N)
        er, _ = unit(th)
        X = X_vl + r[:, None] * er
        V = rng.normal(0, 2, (N, 2))
        if com:
            X_vl, V_vl = centre_of_mass(X, V)
            if np.min(np.hypot(*(X - X_vl).T)) < 1.5:
                continue
        return X, V, X_vl, V_vl, rng.normal(0, 0.5, 2)


def random_gains(rng: np.random.Generator) -> PlainGains:
    return PlainGains(
        K_r=rng.uniform(0.2, 3), K_rdot=rng.uniform(0.2, 3), K_rtheta=rng.uniform(0, 1.5),
        K_theta=rng.uniform(0.2, 3), K_thetadot=rng.uniform(0.2, 3), K_thetad=rng.uniform(0.2, 3),
    )


@pytest.mark.parametrize("seed", range(12))
def test_accelerations_match_the_printed_laws(seed):
    """Eqs. (3), (11) and Section IV-B, all agents and any subset, for random teams and gains."""
    rng = np.random.default_rng(seed)
    N = int(rng.integers(1, 8))
    M = int(rng.choice([d for d in range(1, N + 1) if N % d == 0]))
    K = rng.uniform(-2, 2, M)
    X, V, X_vl, V_vl, A_vl = random_team(rng, N)
    g = random_gains(rng)
    kw = dict(M=M, K=K, r0=rng.uniform(1, 10), omega0=rng.uniform(-1, 1), gains=g)
    j = int(rng.integers(N))
    for constraint in (None, (j, rng.uniform(-4, 4))):
        for simplified in (False, True):
            ref = reference_law(X, V, X_vl, V_vl, A_vl, constraint=constraint, simplified=simplified, **kw)
            got = accelerations(X, V, X_vl, V_vl, A_vl, constraint=constraint, simplified=simplified, **kw)
            assert got.shape == (N, 2)
            np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)
            sub = rng.permutation(N)[: max(1, N // 2)]
            part = accelerations(
                X, V, X_vl, V_vl, A_vl, constraint=constraint, simplified=simplified, agents=sub, **kw
            )
            np.testing.assert_allclose(part, got[sub], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("N", [3, 10, 40, 100])
def test_accelerations_with_shared_polar_state_and_order_parameters(N):
    """The core hands `accelerations` the phase manager's polar state (2) and p_m: same result.

    N = 40 and 100 also take the products path of the harmonics (M·N beyond the exponentials').
    """
    rng = np.random.default_rng(200 + N)
    X, V, X_vl, V_vl, A_vl = random_team(rng, N)
    M = N
    kw = dict(M=M, K=pattern_gains(M), r0=rng.uniform(1, 10), omega0=rng.uniform(-1, 1), gains=random_gains(rng))
    pol = polar(X - X_vl, V - V_vl)
    p = order_parameters(pol[1], M)
    for constraint in (None, (int(rng.integers(N)), float(rng.uniform(-3, 3)))):
        for simplified in (False, True):
            for agents in (None, [0], [N - 1, N // 2]):
                ref = accelerations(X, V, X_vl, V_vl, A_vl, constraint=constraint, simplified=simplified,
                                    agents=agents, **kw)
                got = accelerations(X, V, X_vl, V_vl, A_vl, constraint=constraint, simplified=simplified,
                                    agents=agents, polar_state=pol, p=p, **kw)
                np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
                if agents is None:
                    law = reference_law(X, V, X_vl, V_vl, A_vl, constraint=constraint, simplified=simplified, **kw)
                    np.testing.assert_allclose(got, law, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_law_functions_are_rows_of_accelerations(seed):
    """law3/law9/law11/law14/law_flight: agent k's row of the vectorised `accelerations`."""
    rng = np.random.default_rng(100 + seed)
    N = int(rng.integers(2, 7))
    M = N if seed % 2 else 1
    K = pattern_gains(M)
    X, V, X_vl, V_vl, A_vl = random_team(rng, N)
    kw = dict(M=M, K=K, r0=R0, omega0=W0, gains=random_gains(rng))
    j, theta_d = int(rng.integers(N)), float(rng.uniform(-3, 3))
    c, cv = centre_of_mass(X, V)
    np.testing.assert_allclose(c, X.mean(axis=0))
    np.testing.assert_allclose(cv, V.mean(axis=0))
    full3 = accelerations(X, V, X_vl, V_vl, A_vl, **kw)
    full9 = accelerations(X, V, c, cv, A_vl, **kw)
    full11 = accelerations(X, V, X_vl, V_vl, A_vl, constraint=(j, theta_d), **kw)
    full14 = accelerations(X, V, c, cv, A_vl, constraint=(j, theta_d), **kw)
    flight = accelerations(X, V, X_vl, V_vl, A_vl, simplified=True, **kw)
    flight_c = accelerations(X, V, X_vl, V_vl, A_vl, simplified=True, constraint=(j, theta_d), **kw)
    for k in range(N):
        np.testing.assert_allclose(law3(k, X, V, X_vl, V_vl, A_vl, **kw), full3[k], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(law9(k, X, V, A_vl, **kw), full9[k], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(
            law11(k, X, V, X_vl, V_vl, A_vl, j=j, theta_d=theta_d, **kw), full11[k], rtol=1e-13, atol=1e-13
        )
        np.testing.assert_allclose(
            law14(k, X, V, A_vl, j=j, theta_d=theta_d, **kw), full14[k], rtol=1e-13, atol=1e-13
        )
        np.testing.assert_allclose(law_flight(k, X, V, X_vl, V_vl, A_vl, **kw), flight[k], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(
            law_flight(k, X, V, X_vl, V_vl, A_vl, constraint=(j, theta_d), **kw), flight_c[k],
            rtol=1e-13, atol=1e-13,
        )
    # the constraint acts on agent j only
    others = [k for k in range(N) if k != j]
    np.testing.assert_allclose(full11[others], full3[others], rtol=1e-13, atol=1e-13)


def test_polar_state():
    th = np.array([0.3, 2.0, -2.5])
    r = np.array([2.0, 5.0, 1.5])
    r_dot = np.array([0.4, -1.0, 0.0])
    th_dot = np.array([0.5, -0.2, 1.0])
    er, et = unit(th)
    P = r[:, None] * er
    W = r_dot[:, None] * er + (r * th_dot)[:, None] * et
    rr, tt, rd, td = polar(P, W)
    np.testing.assert_allclose(rr, r, rtol=1e-14)
    np.testing.assert_allclose(tt, th, rtol=1e-14)
    np.testing.assert_allclose(rd, r_dot, atol=1e-14)
    np.testing.assert_allclose(td, th_dot, atol=1e-14)


def test_laws_are_equivariant_under_rotation_translation_and_galilean_shift():
    """What lets the limit cycle be studied in a co-rotating frame (and the VL be anywhere)."""
    rng = np.random.default_rng(5)
    N, M = 4, 4
    X, V, X_vl, V_vl, A_vl = random_team(rng, N)
    kw = dict(M=M, K=pattern_gains(M), r0=R0, omega0=W0, gains=GAINS)
    a = 0.9
    Ra = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    A = accelerations(X, V, X_vl, V_vl, A_vl, constraint=(1, 0.4), **kw)
    A_rot = accelerations(X @ Ra.T, V @ Ra.T, Ra @ X_vl, Ra @ V_vl, Ra @ A_vl, constraint=(1, 0.4 + a), **kw)
    np.testing.assert_allclose(A_rot, A @ Ra.T, atol=1e-12)
    c, w = np.array([30.0, -12.0]), np.array([2.0, 1.5])
    A_shift = accelerations(X + c, V + w, X_vl + c, V_vl + w, A_vl, constraint=(1, 0.4), **kw)
    np.testing.assert_allclose(A_shift, A, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Eq. (6): the time derivative of the Lyapunov function along the closed loop


def v_dot_formula(X, V, X_vl, V_vl, gains, omega0):
    _, _, r_dot, th_dot = polar(X - X_vl, V - V_vl)
    return -(gains.K_rdot * np.sum(r_dot**2) + gains.K_thetadot * np.sum((th_dot - omega0) ** 2)) / gains.K_theta


@pytest.mark.parametrize("seed", range(10))
def test_lyapunov_derivative_is_eq_6(seed):
    """dV/dt along (3) with a moving VL, along (9) with the VL at the centre of mass (any u_d),
    and dW/dt (Eq. 12) along (11) and (14) with theta_d = theta_d0 + omega0·t, all equal (6)."""
    rng = np.random.default_rng(200 + seed)
    N = int(rng.integers(2, 7))
    M = int(rng.choice([d for d in range(1, N + 1) if N % d == 0]))
    K = rng.uniform(-2, 2, M)
    g = random_gains(rng)
    omega0 = float(rng.uniform(-1, 1))
    kw = dict(M=M, K=K, r0=float(rng.uniform(1, 6)), omega0=omega0, gains=g)
    h = 1e-6
    j, th_d0 = int(rng.integers(N)), float(rng.uniform(-3, 3))

    def W_extra(X, V, X_vl, t, with_constraint):
        if not with_constraint:
            return 0.0
        th_j = math.atan2(X[j, 1] - X_vl[1], X[j, 0] - X_vl[0])
        return g.K_thetad / g.K_theta * (1 - math.cos(th_j - (th_d0 + omega0 * t)))

    for with_constraint in (False, True):
        # (3) / (11): a known VL trajectory with constant acceleration A_vl
        X, V, X_vl, V_vl, A_vl = random_team(rng, N)
        t0 = float(rng.uniform(0, 10))

        def flow3(s, t, wc=with_constraint, A_vl=A_vl):
            X, V, Xv, Vv = s[: 2 * N].reshape(N, 2), s[2 * N : 4 * N].reshape(N, 2), s[-4:-2], s[-2:]
            con = (j, th_d0 + omega0 * t) if wc else None
            A = accelerations(X, V, Xv, Vv, A_vl, constraint=con, **kw)
            return np.concatenate([V.ravel(), A.ravel(), Vv, A_vl])

        def W3(s, t, wc=with_constraint):
            X, V, Xv, Vv = s[: 2 * N].reshape(N, 2), s[2 * N : 4 * N].reshape(N, 2), s[-4:-2], s[-2:]
            return lyapunov(X, V, Xv, Vv, **kw) + W_extra(X, V, Xv, t, wc)

        s = np.concatenate([X.ravel(), V.ravel(), X_vl, V_vl])
        f = flow3(s, t0)
        dW = (W3(s + h * f, t0 + h) - W3(s - h * f, t0 - h)) / (2 * h)
        expected = v_dot_formula(X, V, X_vl, V_vl, g, omega0)
        assert dW == pytest.approx(expected, rel=1e-5, abs=1e-6), ("law 11" if with_constraint else "law 3")

        # (9) / (14): the VL is the centre of mass (8), u_d arbitrary
        X, V, _, _, u_d = random_team(rng, N, com=True)

        def flow9(s, t, wc=with_constraint, u_d=u_d):
            X, V = s[: 2 * N].reshape(N, 2), s[2 * N :].reshape(N, 2)
            Xv, Vv = centre_of_mass(X, V)
            con = (j, th_d0 + omega0 * t) if wc else None
            return np.concatenate([V.ravel(), accelerations(X, V, Xv, Vv, u_d, constraint=con, **kw).ravel()])

        def W9(s, t, wc=with_constraint):
            X, V = s[: 2 * N].reshape(N, 2), s[2 * N :].reshape(N, 2)
            Xv, Vv = centre_of_mass(X, V)
            return lyapunov(X, V, Xv, Vv, **kw) + W_extra(X, V, Xv, t, wc)

        s = np.concatenate([X.ravel(), V.ravel()])
        f = flow9(s, t0)
        dW = (W9(s + h * f, t0 + h) - W9(s - h * f, t0 - h)) / (2 * h)
        expected = v_dot_formula(X, V, *centre_of_mass(X, V), g, omega0)
        assert dW == pytest.approx(expected, rel=1e-5, abs=1e-6), ("law 14" if with_constraint else "law 9")


def test_lyapunov_is_bounded_below_by_U_star_and_attains_it_on_the_limit_cycle():
    rng = np.random.default_rng(9)
    for N, M in ((3, 3), (4, 1), (6, 2)):
        K = pattern_gains(M)
        U_star = pattern_minimum(N, M, K)
        kw = dict(M=M, K=K, r0=R0, omega0=W0, gains=GAINS)
        X, V = on_circle(pattern(N, M))
        assert lyapunov(X, V, Z2, Z2, **kw) == pytest.approx(U_star, abs=1e-12)
        for _ in range(50):
            X, V, X_vl, V_vl, _ = random_team(rng, N)
            assert lyapunov(X, V, X_vl, V_vl, **kw) > U_star


# ---------------------------------------------------------------------------------------------
# Theorem 2.2 (and Cor. 2.4): convergence to the limit cycle (4) from random starts


def rk4(acc, X, V, T, dt, observe):
    """Fixed-step classical RK4 for X'' = acc(t, X, V); observe(t, X, V) after every step."""
    t = 0.0
    observe(t, X, V)
    for i in range(round(T / dt)):
        k1x, k1v = V, acc(t, X, V)
        k2x, k2v = V + 0.5 * dt * k1v, acc(t + 0.5 * dt, X + 0.5 * dt * k1x, V + 0.5 * dt * k1v)
        k3x, k3v = V + 0.5 * dt * k2v, acc(t + 0.5 * dt, X + 0.5 * dt * k2x, V + 0.5 * dt * k2v)
        k4x, k4v = V + dt * k3v, acc(t + dt, X + dt * k3x, V + dt * k3v)
        X = X + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        V = V + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t = (i + 1) * dt
        observe(t, X, V)
    return X, V


def converge(N, M, seed, constraint_j=None, T=180.0, dt=0.05):
    """Random start, law (3) about a VL fixed at the origin (law (11) if constraint_j is given)."""
    rng = np.random.default_rng(seed)
    K = pattern_gains(M)
    kw = dict(M=M, K=K, r0=R0, omega0=W0, gains=GAINS)
    r = rng.uniform(2.0, 5.0, N)
    er, _ = unit(rng.uniform(0, 2 * math.pi, N))
    X0 = r[:, None] * er
    V0 = rng.normal(0, 1.0, (N, 2))
    th_d0 = float(rng.uniform(-math.pi, math.pi))

    def theta_d(t):
        return th_d0 + W0 * t

    def acc(t, X, V):
        con = None if constraint_j is None else (constraint_j, theta_d(t))
        return accelerations(X, V, Z2, Z2, Z2, constraint=con, **kw)

    trace = {"W": [], "rmin": math.inf}

    def observe(t, X, V):
        W = lyapunov(X, V, Z2, Z2, **kw)
        if constraint_j is not None:
            th_j = math.atan2(X[constraint_j, 1], X[constraint_j, 0])
            W += GAINS.K_thetad / GAINS.K_theta * (1 - math.cos(th_j - theta_d(t)))
        trace["W"].append(W)
        trace["rmin"] = min(trace["rmin"], float(np.min(np.hypot(X[:, 0], X[:, 1]))))

    X, V = rk4(acc, X0, V0, T, dt, observe)
    r, th, r_dot, th_dot = polar(X, V)
    return dict(
        r=r, th=th, r_dot=r_dot, th_dot=th_dot, W=np.array(trace["W"]), rmin=trace["rmin"], K=K,
        theta_d=theta_d(T),
    )


def assert_lyapunov_non_increasing(W):
    tol = 1e-9 * (abs(W[0]) + 1.0)
    steps = np.diff(W)
    assert steps.max() <= tol, f"V increased by {steps.max():.3g} at step {int(steps.argmax())}"
    assert W[-1] < W[0]


@pytest.mark.parametrize(("N", "M", "seed"), [(3, 3, 0), (3, 3, 1), (4, 4, 2), (6, 6, 3)])
def test_theorem_2_2_splay_from_random_starts(N, M, seed):
    res = converge(N, M, seed)
    assert res["rmin"] > 1.5 * R_MIN  # the polar frame stayed exact along the whole transient
    assert np.max(np.abs(res["r"] - R0)) < 1e-3
    assert np.max(np.abs(res["r_dot"])) < 1e-3
    assert np.max(np.abs(res["th_dot"] - W0)) < 1e-3
    U_star = pattern_minimum(N, M, res["K"])
    assert potential(res["th"], M, res["K"]) - U_star < 1e-6
    # splay: consecutive phases 2·pi/N apart
    ph = np.sort(np.mod(res["th"], 2 * math.pi))
    gaps = np.diff(ph, append=ph[0] + 2 * math.pi)
    np.testing.assert_allclose(gaps, 2 * math.pi / N, atol=1e-3)
    assert_lyapunov_non_increasing(res["W"])
    assert res["W"][-1] == pytest.approx(U_star, abs=1e-6)


@pytest.mark.parametrize(("N", "seed"), [(3, 10), (5, 11)])
def test_theorem_2_2_sync_from_random_starts(N, seed):
    res = converge(N, 1, seed)
    assert res["rmin"] > 1.5 * R_MIN
    assert np.max(np.abs(res["r"] - R0)) < 1e-3
    assert np.max(np.abs(res["th_dot"] - W0)) < 1e-3
    assert phase_spread(res["th"]) < 1e-3
    assert_lyapunov_non_increasing(res["W"])
    assert res["W"][-1] == pytest.approx(pattern_minimum(N, 1, res["K"]), abs=1e-6)


def test_theorem_2_2_general_pattern_reaches_the_critical_set():
    """For 1 < M < N the theorem only promises the critical set of U (LaSalle): dU/dtheta = 0."""
    res = converge(6, 2, 12)
    assert np.max(np.abs(res["r"] - R0)) < 1e-3
    assert np.max(np.abs(res["th_dot"] - W0)) < 1e-3
    assert np.max(np.abs(potential_gradient(res["th"], 2, res["K"]))) < 1e-3
    assert_lyapunov_non_increasing(res["W"])


def test_corollary_2_4_phase_constraint_from_a_random_start():
    N, j = 3, 0
    res = converge(N, N, 13, constraint_j=j)
    assert res["rmin"] > 1.5 * R_MIN
    assert np.max(np.abs(res["r"] - R0)) < 1e-3
    assert np.max(np.abs(res["th_dot"] - W0)) < 1e-3
    assert abs(math.remainder(res["th"][j] - res["theta_d"], 2 * math.pi)) < 1e-3
    assert potential(res["th"], N, res["K"]) - pattern_minimum(N, N, res["K"]) < 1e-6
    assert_lyapunov_non_increasing(res["W"])  # W of Eq. (12)


# ---------------------------------------------------------------------------------------------
# Eqs. (7), (10), (13), (15): the linearisation about the limit cycle


def jacobian(f, x, h=1e-6):
    n = x.size
    J = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        J[:, i] = (f(x + e) - f(x - e)) / (2 * h)
    return J


def polar_field(N, M, constraint=None):
    """Closed loop (3)/(11) in x = [r, r_dot, phi, theta_dot] with phi = theta - omega0·t, VL fixed.

    The co-rotating phase phi turns the limit cycle (4) into a fixed point; the field does not
    depend on t because the law is rotation-equivariant (theta_d co-rotates with the frame).
    """
    K = pattern_gains(M)

    def f(x):
        r, rd, th, thd = x.reshape(4, N)
        er, et = unit(th)
        X, V = r[:, None] * er, rd[:, None] * er + (r * thd)[:, None] * et
        A = accelerations(X, V, Z2, Z2, Z2, M=M, K=K, r0=R0, omega0=W0, gains=JGAINS, constraint=constraint)
        a_r, a_t = np.sum(A * er, axis=1), np.sum(A * et, axis=1)
        return np.concatenate([rd, a_r + r * thd**2, thd - W0, (a_t - 2 * rd * thd) / r])

    return f, K


def F_matrix(N, A):
    """Eq. (7) as it follows from (3): r'' = -K_r·dr - K_rdot·dr_dot and
    theta'' = -(K_theta/r0²)·A·dtheta - (K_thetadot/r0²)·dtheta_dot. (The paper prints -K_r for
    the dr_dot block and -K_theta/r0² for the dtheta_dot block: typos, which JGAINS tells apart.)"""
    eye, zero = np.eye(N), np.zeros((N, N))
    return np.block([
        [zero, eye, zero, zero],
        [-JGAINS.K_r * eye, -JGAINS.K_rdot * eye, zero, zero],
        [zero, zero, zero, eye],
        [zero, zero, -JGAINS.K_theta / R0**2 * A, -JGAINS.K_thetadot / R0**2 * eye],
    ])


CASES = [(N, M) for N in range(2, 7) for M in sorted({1, N})] + [(6, 2), (6, 3)]


@pytest.mark.parametrize(("N", "M"), CASES)
def test_eq_7_jacobian_at_the_limit_cycle(N, M):
    """The numerical Jacobian is F(theta*) of (7), A the Hessian of U; its spectrum is a single 0
    (the steady rotation) and the rest strictly in the left half-plane. Splay, sync and the
    other patterns alike; the phase constraint (13) adds -K_thetad/r0² at (3N+j, 2N+j) and the
    zero disappears."""
    f, K = polar_field(N, M)
    th = pattern(N, M)
    x = np.concatenate([np.full(N, R0), np.zeros(N), th, np.full(N, W0)])
    assert np.max(np.abs(f(x))) < 1e-12  # (4) is a fixed point in the co-rotating frame
    J = jacobian(f, x)
    A = jacobian(lambda t: potential_gradient(t, M, K), th)
    np.testing.assert_allclose(J, F_matrix(N, A), atol=1e-8)
    hess_ev = np.linalg.eigvalsh(A)
    assert abs(hess_ev[0]) < 1e-8 and hess_ev[1] > 0.1  # A >= 0 with the rotation as its only kernel
    ev = np.linalg.eigvals(J)
    near_zero = np.abs(ev) < 1e-6
    assert near_zero.sum() == 1
    assert np.max(ev[~near_zero].real) < -0.03

    j = N - 1
    fc, _ = polar_field(N, M, constraint=(j, th[j]))
    assert np.max(np.abs(fc(x))) < 1e-12
    Jc = jacobian(fc, x)
    dF = np.zeros_like(Jc)
    dF[3 * N + j, 2 * N + j] = -JGAINS.K_thetad / R0**2
    np.testing.assert_allclose(Jc, F_matrix(N, A) + dF, atol=1e-8)
    assert np.max(np.linalg.eigvals(Jc).real) < -0.03


def rotating_field(N, M, com, constraint=None):
    """Closed loop in Cartesian coordinates of the frame turning at omega0 about the origin:
    state s = [Y (N,2), Y' (N,2)], X = R(t)·Y. With the VL at the origin (law 3/11) or at the
    centre of mass (law 9/14, u_d = 0). Coriolis and centrifugal terms make the field
    autonomous, so the limit cycle is a fixed point and Jacobian eigenvalues are exponents."""
    K = pattern_gains(M)

    def f(s):
        Y, W = s[: 2 * N].reshape(N, 2), s[2 * N :].reshape(N, 2)
        V = W + W0 * Y @ ROT90.T
        X_vl, V_vl = centre_of_mass(Y, V) if com else (Z2, Z2)
        A = accelerations(Y, V, X_vl, V_vl, Z2, M=M, K=K, r0=R0, omega0=W0, gains=JGAINS, constraint=constraint)
        return np.concatenate([W.ravel(), (A - 2 * W0 * W @ ROT90.T + W0**2 * Y).ravel()])

    return f


def split_spectrum(ev):
    zero = np.abs(ev) < 1e-6
    plus = np.abs(ev - 1j * W0) < 1e-3
    minus = np.abs(ev + 1j * W0) < 1e-3
    rest = ev[~(zero | plus | minus)]
    return int(zero.sum()), int(plus.sum()), int(minus.sum()), rest


@pytest.mark.parametrize(("N", "M"), CASES)
def test_cartesian_rotating_frame_fixed_vl(N, M):
    """The same statement in Cartesian coordinates: law (3) a single zero, law (11) none."""
    th = pattern(N, M)
    Y, _ = on_circle(th)
    s = np.concatenate([Y.ravel(), np.zeros(2 * N)])
    f = rotating_field(N, M, com=False)
    assert np.max(np.abs(f(s))) < 1e-12
    J = jacobian(f, s)
    zero, plus, minus, rest = split_spectrum(np.linalg.eigvals(J))
    assert (zero, plus, minus) == (1, 0, 0)
    assert np.max(rest.real) < -0.03
    # the zero mode is the steady rotation: dY_k = J·Y_k
    v0 = np.concatenate([(Y @ ROT90.T).ravel(), np.zeros(2 * N)])
    assert np.linalg.norm(J @ v0) < 1e-8 * np.linalg.norm(v0)
    fc = rotating_field(N, M, com=False, constraint=(0, th[0]))
    assert np.max(np.linalg.eigvals(jacobian(fc, s)).real) < -0.03


@pytest.mark.parametrize("N", [2, 3, 4, 5, 6])
def test_theorem_2_3_and_corollary_2_5_vl_at_centre_of_mass(N):
    """Splay with the VL at the centre of mass (law 9, u_d = 0): besides the zero of the rotation,
    eigenvalues +-i·omega0 (the translational shift of the circle, Eq. 10); everything else in
    the open left half-plane. In the full 4N-dimensional state each of +-i·omega0 is a 2x2 Jordan
    block (the uniform position shift is the eigenvector, the uniform velocity shift the
    generalised one). The phase constraint (law 14, Eq. 15) removes the zero, not +-i·omega0."""
    th = pattern(N, N)
    Y, _ = on_circle(th)
    s = np.concatenate([Y.ravel(), np.zeros(2 * N)])
    f = rotating_field(N, N, com=True)
    assert np.max(np.abs(f(s))) < 1e-12
    J = jacobian(f, s)
    zero, plus, minus, rest = split_spectrum(np.linalg.eigvals(J))
    assert (zero, plus, minus) == (1, 2, 2)
    assert np.max(rest.real) < -0.03
    for sign in (1.0, -1.0):
        lam = sign * 1j * W0
        u = np.array([1.0, sign * 1j])  # J·u = i·sign·u: a fixed inertial offset seen from the frame
        v = np.concatenate([np.tile(u, N), lam * np.tile(u, N)])
        assert np.linalg.norm(J @ v - lam * v) < 1e-8 * np.linalg.norm(v)
        sv = np.linalg.svd(J - lam * np.eye(4 * N), compute_uv=False)
        assert sv[-1] < 1e-8 and sv[-2] > 1e-3  # geometric multiplicity one: a Jordan block
    v0 = np.concatenate([(Y @ ROT90.T).ravel(), np.zeros(2 * N)])
    assert np.linalg.norm(J @ v0) < 1e-8 * np.linalg.norm(v0)

    fc = rotating_field(N, N, com=True, constraint=(0, th[0]))
    assert np.max(np.abs(fc(s))) < 1e-12
    zero, plus, minus, rest = split_spectrum(np.linalg.eigvals(jacobian(fc, s)))
    assert (zero, plus, minus) == (0, 2, 2)
    assert np.max(rest.real) < -0.03


# ---------------------------------------------------------------------------------------------
# Anti-collision (Section III-B)


def phi(d, radius, gain):
    return 0.5 * gain * (1 / d - 1 / radius) ** 2 if d < radius else 0.0


def test_anticollision_is_zero_outside_its_radius():
    own = np.array([0.0, 0.0, 100.0])
    R = 15.0
    # beyond the radius horizontally, or at least the vertical margin above or below
    for other in ([15.0, 0.0, 100.0], [20.0, 5.0, 103.0], [3.0, 4.0, 110.0], [0.0, 0.0, 80.0]):
        np.testing.assert_array_equal(
            avoidance_acceleration(own, np.array([other]), R, 60.0, vertical_margin=10.0), [0.0, 0.0])
    np.testing.assert_array_equal(avoidance_acceleration(own, np.zeros((0, 3)), R, 60.0), [0.0, 0.0])


def test_anticollision_pushes_apart_and_grows_as_the_distance_shrinks():
    R, gain = 15.0, 60.0
    own = np.array([10.0, -4.0, 50.0])
    direction = np.array([math.cos(1.1), math.sin(1.1), 0.0])
    mags = []
    for d in np.linspace(14.9, 0.6, 60):
        other = own + d * direction
        a = avoidance_acceleration(own, other[None, :], R, gain)
        assert a.shape == (2,)
        # straight away from the other agent
        assert np.dot(a, -direction[:2]) == pytest.approx(np.linalg.norm(a), rel=1e-12)
        assert np.linalg.norm(a) > 0
        mags.append(np.linalg.norm(a))
        # it is minus the horizontal gradient of the potential gain/2·(1/d - 1/R)²
        h = 1e-6
        grad = [
            (phi(np.linalg.norm(own + h * e - other), R, gain) - phi(np.linalg.norm(own - h * e - other), R, gain))
            / (2 * h)
            for e in np.eye(3)[:2]
        ]
        np.testing.assert_allclose(a, -np.array(grad), rtol=1e-5, atol=1e-9)
    assert np.all(np.diff(mags) > 0)
    assert mags[-1] > 1e3 * mags[0]


def test_anticollision_judges_pairs_within_the_vertical_margin_on_horizontal_distance():
    R, gain = 15.0, 60.0
    own = np.zeros(3)
    # 9.9 m above, 3 m aside: within the 10 m margin, so judged at 3 m (not 10.4 m in 3-D)
    a = avoidance_acceleration(own, np.array([[3.0, 0.0, 9.9]]), R, gain, vertical_margin=10.0)
    assert a[0] == pytest.approx(-gain * (1 / 3.0 - 1 / R) / 9.0, rel=1e-12)
    assert a[1] == 0.0
    # 10 m above, 1.8 m aside (the paper's stacked layers in Phase 2): left to the layers
    np.testing.assert_array_equal(
        avoidance_acceleration(own, np.array([[1.8, 0.0, 10.0]]), R, gain, vertical_margin=10.0), [0.0, 0.0])
    others = np.array([[4.0, 0.0, 0.0], [0.0, -6.0, 0.0], [40.0, 40.0, 0.0]])
    total = avoidance_acceleration(own, others, R, gain)
    parts = sum(avoidance_acceleration(own, o[None, :], R, gain) for o in others)
    np.testing.assert_allclose(total, parts, rtol=1e-14)
    assert total[0] < 0 < total[1]
    # symmetric neighbours cancel
    sym = np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    np.testing.assert_allclose(avoidance_acceleration(own, sym, R, gain), [0.0, 0.0], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Acceleration -> GUIDED command (airspeed, course, altitude) inside the envelope


@st.composite
def envelopes(draw):
    lo = draw(st.floats(6.0, 25.0))
    return Envelope(
        airspeed_min=lo, airspeed_max=lo + draw(st.floats(2.0, 20.0)), max_bank_deg=draw(st.floats(5.0, 75.0))
    )


@st.composite
def links(draw):
    return AutopilotSettings(tau_speed=draw(st.floats(0.1, 5.0)), tau_course=draw(st.floats(0.1, 5.0)))


accel_component = st.one_of(st.floats(-60.0, 60.0), st.floats(-1e-12, 1e-12))


def wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


@settings(max_examples=300, deadline=None)
@given(
    envelopes(), links(), accel_component, accel_component, st.floats(1.01, 45.0),
    st.floats(-math.pi, math.pi), st.floats(0.0, 60.0), st.floats(0.0, 500.0),
)
def test_command_never_leaves_the_envelope(env, link, ax, ay, speed, heading, airspeed, altitude):
    vel = (speed * math.cos(heading), speed * math.sin(heading))
    cmd = acceleration_to_command((ax, ay), vel, airspeed, altitude, env, link)
    assert env.airspeed_min <= cmd.airspeed <= env.airspeed_max
    assert 0.0 <= cmd.course_deg < 360.0
    assert cmd.altitude == altitude
    assert cmd.lateral_accel == pytest.approx(G * math.tan(math.radians(env.max_bank_deg)), rel=1e-12)
    V = math.hypot(*vel)
    track = math.degrees(math.atan2(vel[0], vel[1]))  # compass: clockwise from north
    change = math.radians(wrap180(cmd.course_deg - track))
    w_max = G * math.tan(math.radians(env.max_bank_deg)) / V
    assert abs(change) / link.tau_course <= w_max * (1 + 1e-9) + 1e-12
    # and it is the commanded turn: towards the velocity asked tau_course ahead, or a turn rate of
    # a_n/V held for tau_course if that is more, clipped to the bank limit (compass turns clockwise)
    tx, ty = vel[0] / V, vel[1] / V
    dx, dy = vel[0] + ax * link.tau_course, vel[1] + ay * link.tau_course
    want = math.atan2(tx * dy - ty * dx, tx * dx + ty * dy)
    a_n = tx * ay - ty * ax
    if abs(a_n) * link.tau_course / V > abs(want):
        want = a_n * link.tau_course / V
    w = min(max(want, -w_max * link.tau_course), w_max * link.tau_course)
    if abs(w) < math.pi - 1e-6:
        assert change == pytest.approx(-w, abs=1e-9)
    a_t = ax * tx + ay * ty
    # A turn the bank limit cannot give is had by flying slower, at the same turn rate.
    a_max = G * math.tan(math.radians(env.max_bank_deg))
    cap = V * a_max / abs(a_n) if abs(a_n) > a_max else math.inf
    expected = min(max(min(airspeed + a_t * link.tau_speed, cap), env.airspeed_min), env.airspeed_max)
    assert cmd.airspeed == pytest.approx(expected, rel=1e-12)
    # The roll for a_n, right wing down for a clockwise (negative a_n) turn, within the bank limit.
    bank = math.radians(env.max_bank_deg)
    assert cmd.roll == pytest.approx(min(max(-math.atan(a_n / G), -bank), bank), abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(envelopes(), links(), st.floats(-20.0, 20.0), st.floats(-20.0, 20.0), st.floats(0.0, 0.99))
def test_command_without_a_track_flies_mid_envelope_along_the_acceleration(env, link, ax, ay, speed):
    cmd = acceleration_to_command((ax, ay), (speed * 0.6, -speed * 0.8), 15.0, 80.0, env, link)
    assert cmd.airspeed == pytest.approx(0.5 * (env.airspeed_min + env.airspeed_max))
    assert 0.0 <= cmd.course_deg < 360.0
    if math.hypot(ax, ay) > 1e-9:
        assert abs(wrap180(cmd.course_deg - math.degrees(math.atan2(ax, ay)))) < 1e-9


def test_course_never_rounds_up_to_360():
    """A turn of one ulp to the left of north: (90 - 90.00000000000001) % 360 rounds to 360.0,
    which ArduPlane DENIES (heading >= 360)."""
    env, link = Envelope(), AutopilotSettings()
    for a in (2.2e-15, 2.5e-15, 3e-15):
        cmd = acceleration_to_command((-a, 0.0), (0.0, 15.0), 15.0, 60.0, env, link)
        assert 0.0 <= cmd.course_deg < 360.0
    assert compass_deg(-1e-300, 1.0) < 360.0
    assert compass_deg(0.0, 1.0) == 0.0
    assert compass_deg(1.0, 0.0) == pytest.approx(90.0)
    assert compass_deg(0.0, -1.0) == pytest.approx(180.0)
    assert compass_deg(-1.0, 0.0) == pytest.approx(270.0)


def run_budget(budget: CommandBudget, commands, rate_hz: float = 10.0, seconds: float = 60.0):
    """Call `due` at rate_hz; returns [(t, kind, value)] of what was sent."""
    sent = []
    for i in range(round(seconds * rate_hz)):
        t = i / rate_hz
        cmd = commands(i, t)
        for kind in budget.due(cmd, t):
            value = {"course": cmd.course_deg, "airspeed": cmd.airspeed, "altitude": cmd.altitude}[kind]
            sent.append((t, kind, value))
    return sent


@pytest.mark.parametrize("rate", [1.0, 2.5, 5.0, 15.0])
def test_command_budget_never_exceeds_its_budget(rate):
    link = AutopilotSettings(max_commands_per_s=rate)
    rng = np.random.default_rng(int(rate * 10))

    def jumpy(i, t):  # every value far outside its deadband at every call: 30 wanted per second
        return GuidedCommand(
            float(rng.uniform(10, 22)), float(rng.uniform(0, 360)), 6.0, float(rng.uniform(40, 120))
        )

    sent = run_budget(CommandBudget(link), jumpy)
    times = np.array([t for t, _, _ in sent])
    # a token bucket of one second: at most rate·(w + 1) in any window of w seconds
    for w in (0.1, 1.0, 5.0, 60.0):
        counts = np.searchsorted(times, times + w - 1e-9, side="right") - np.arange(times.size)
        assert counts.max() <= rate * (w + 1) + 1e-9, (w, counts.max())
    assert len(sent) >= 0.95 * rate * 60  # and the budget is used, not wasted
    kinds = {k for _, k, _ in sent}
    assert kinds == {"course", "airspeed", "altitude"}


def test_command_budget_respects_the_deadbands():
    link = AutopilotSettings(max_commands_per_s=100.0)  # plenty: only the deadbands decide
    budget = CommandBudget(link, refresh_s=3.0)
    rng = np.random.default_rng(3)

    def drifting(i, t):
        return GuidedCommand(
            15.0 + (0.05 * i) % 3.0,  # ramps of 0.05 m/s per call (deadband 0.2)
            (350.0 + 0.3 * i) % 360.0,  # 0.3 deg per call through north (deadband 1.0)
            6.0,
            100.0 + float(rng.uniform(-0.2, 0.2)),  # jitter inside the 0.5 m deadband
        )

    band = {"course": link.deadband_course_deg, "airspeed": link.deadband_speed, "altitude": link.deadband_alt}
    last: dict[str, tuple[float, float]] = {}
    for i in range(600):
        t = i / 10
        cmd = drifting(i, t)
        out = budget.due(cmd, t)
        value = {"course": cmd.course_deg, "airspeed": cmd.airspeed, "altitude": cmd.altitude}
        for kind in ("course", "airspeed", "altitude"):
            if kind in out:
                if kind in last:
                    t_old, v_old = last[kind]
                    diff = abs(wrap180(value[kind] - v_old)) if kind == "course" else abs(value[kind] - v_old)
                    # a send is either a change beyond the deadband or the periodic refresh
                    assert diff > band[kind] or t - t_old >= 3.0 - 1e-9, (kind, t, diff)
                last[kind] = (t, value[kind])
            else:
                t_old, v_old = last[kind]
                diff = abs(wrap180(value[kind] - v_old)) if kind == "course" else abs(value[kind] - v_old)
                assert diff <= band[kind] + 1e-9, (kind, t, diff)  # nothing beyond the band is held
                assert t - t_old < 3.0 + 1e-9
    # the jittering altitude only went out on refreshes: t = 0, 3, ..., 57
    sends = [t for t, k, _ in run_budget(CommandBudget(link), drifting) if k == "altitude"]
    assert sends == pytest.approx([3.0 * n for n in range(20)])


def test_command_budget_constant_command_and_course_wrap():
    link = AutopilotSettings(max_commands_per_s=15.0)
    sent = run_budget(CommandBudget(link, refresh_s=3.0), lambda i, t: GuidedCommand(15.0, 359.6, 6.0, 80.0))
    for kind in ("course", "airspeed", "altitude"):
        assert [t for t, k, _ in sent if k == kind] == pytest.approx([3.0 * n for n in range(20)])
    # 359.6 -> 0.2 is a 0.6 deg change: inside the 1 deg deadband, not a 359.4 deg one
    b = CommandBudget(link, refresh_s=3.0)
    assert set(b.due(GuidedCommand(15.0, 359.6, 6.0, 80.0), 0.0)) == {"course", "airspeed", "altitude"}
    assert b.due(GuidedCommand(15.0, 0.2, 6.0, 80.0), 0.1) == []
    assert b.due(GuidedCommand(15.0, 1.0, 6.0, 80.0), 0.2) == ["course"]
    assert b.sent.course_deg == 1.0


def test_command_budget_sends_the_largest_relative_change_first():
    link = AutopilotSettings(max_commands_per_s=1.0)
    b = CommandBudget(link)
    assert b.due(GuidedCommand(15.0, 90.0, 6.0, 80.0), 0.0) == ["course"]  # one token in the bucket
    assert len(b.due(GuidedCommand(15.0, 90.0, 6.0, 80.0), 1.0)) == 1
    assert len(b.due(GuidedCommand(15.0, 90.0, 6.0, 80.0), 2.0)) == 1
    # course +2 deadbands, airspeed +10 deadbands, one token: the airspeed goes first
    assert b.due(GuidedCommand(17.0, 92.0, 6.0, 80.0), 3.0) == ["airspeed"]
    assert b.due(GuidedCommand(17.0, 92.0, 6.0, 80.0), 4.0) == ["course"]


def test_command_budget_below_one_command_per_second_still_sends():
    link = AutopilotSettings(max_commands_per_s=0.5)
    sent = run_budget(CommandBudget(link), lambda i, t: GuidedCommand(15.0 + i % 2, 10.0 * (i % 7), 6.0, 80.0))
    assert 0.9 * 0.5 * 60 <= len(sent) <= 0.5 * 61


def test_turn_efficiency_learns_a_slipping_airframe() -> None:
    """A steady 25 deg turn that gives 0.73 of g·tan(bank), as ArduPlane SITL's plane does."""
    from onboard.law.commands import TurnEfficiency

    est = TurnEfficiency()
    V, bank, true_eff = 15.3, math.radians(25.0), 0.73
    rate = true_eff * G * math.tan(bank) / V
    heading = 0.0
    for i in range(600):  # 60 s at 10 Hz
        est.update(i * 0.1, heading, bank, V)
        heading = (heading + rate * 0.1 + math.pi) % (2 * math.pi) - math.pi
    assert est.value == pytest.approx(true_eff, abs=0.01)
    # Wings level says nothing; a sample beyond the bounds is clipped.
    before = est.value
    est.update(61.0, heading, 0.0, V)
    assert est.value == before
    for i in range(600):
        est.update(61.1 + i * 0.1, heading, bank, V)
        heading = (heading + 5 * rate * 0.1 + math.pi) % (2 * math.pi) - math.pi
    assert est.value <= est.hi + 1e-12
