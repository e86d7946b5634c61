"""The coordination controller of Section II: the (M,N)-potential and the control laws.

Pure numpy, no IO, no clock. Every law returns the 2-D acceleration of agents from the team's
positions ``X`` and velocities ``V`` (shape (N, 2), the local horizontal frame in metres), the
virtual leader's motion and the settings of Table I. The daemon, the lockstep simulator and the
tests all call these very functions.

Notation is the paper's: ``theta`` phases about the VL, ``r0`` and ``omega0`` the limit cycle
(4), ``K_r``, ``K_rdot``, ``K_rtheta``, ``K_theta``, ``K_thetadot``, ``K_thetad`` the gains of
(3) and (11), ``K`` the potential's gains K_1..K_M.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
# A point or velocity read by index (a tuple or an array), never broadcast.
Vector = Sequence[float] | np.ndarray

# Below this distance to the VL the polar frame is meaningless (u_theta divides by r).
R_MIN = 1.0


class LawGains(Protocol):
    """The gains the laws read (onboard.mission.Gains provides them), read-only."""

    @property
    def K_r(self) -> float: ...
    @property
    def K_rdot(self) -> float: ...
    @property
    def K_rtheta(self) -> float: ...
    @property
    def K_theta(self) -> float: ...
    @property
    def K_thetadot(self) -> float: ...
    @property
    def K_thetad(self) -> float: ...


@dataclass(frozen=True, slots=True)
class PlainGains:
    """Gains given directly, for tests and for guidance that reuses the laws."""

    K_r: float = 1.0
    K_rdot: float = 1.0
    K_rtheta: float = 0.0
    K_theta: float = 1.0
    K_thetadot: float = 1.0
    K_thetad: float = 1.0


# ---------------------------------------------------------------------------------------------
# (M, N)-potential, Eq. (1)


def pattern_gains(M: int, magnitude: float = 1.0) -> Array:
    """Gains K_1..K_M whose global minima are exactly the (M,N)-patterns (Theorem 2.1).

    K_m > 0 for m < M and K_M < 0.
    """
    return _pattern_gains(int(M), float(magnitude)).copy()


@lru_cache(maxsize=256)
def _pattern_gains(M: int, magnitude: float) -> Array:
    """pattern_gains, cached read-only: the core asks for the same gains every tick."""
    if M < 1:
        raise ValueError(f"M = {M}: must be at least 1")
    K = np.full(M, magnitude)
    K[-1] = -magnitude
    K.setflags(write=False)
    return K


def pattern_minimum(N: int, M: int, K: ArrayLike) -> float:
    """U* = K_M·N / (2M²), the value of Eq. (1) on an (M,N)-pattern."""
    return float(np.asarray(K, dtype=float)[M - 1]) * N / (2.0 * M * M)


@dataclass(frozen=True, slots=True)
class Pattern:
    """What the laws read of an (M,N)-pattern's potential, the same at every tick of a team."""

    K: Array  # K_1..K_M (pattern_gains), read-only
    K_max: float  # max |K_m|: the tie-break's scale
    weights: Array  # potential_weights: Eq. (1) is their sum weighted by |p_m|², read-only
    U_star: float  # pattern_minimum


@lru_cache(maxsize=256)
def pattern(N: int, M: int, magnitude: float) -> Pattern:
    """The Pattern of N agents in M groups with gains of ``magnitude`` (Gains.K_pattern), cached:
    the phase manager and the core ask for it at every tick."""
    K = _pattern_gains(int(M), float(magnitude))
    w = potential_weights(N, M, K)
    w.setflags(write=False)
    return Pattern(K, float(np.max(np.abs(K))), w, pattern_minimum(N, M, K))


# Below this many harmonics (M·N) the complex exponentials are cheaper than the products.
_EXP_MAX = 256


def _powers(z: NDArray[np.complex128], M: int) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """(A, B) with A[a] = z^(a+1), B[b] = z^(b·n) for n = len(A): z^m = B[(m-1)//n]·A[(m-1)%n].

    exp(i·m·theta) by products of exp(i·theta) instead of M·N complex exponentials (15x slower
    at M = N = 100); two short chains of about sqrt(M) products keep the rounding near 1e-14.
    """
    n = math.isqrt(M - 1) + 1
    A = np.empty((n, z.size), dtype=complex)
    A[0] = z
    for a in range(1, n):
        np.multiply(A[a - 1], z, out=A[a])
    nb = (M - 1) // n + 1
    B = np.empty((nb, z.size), dtype=complex)
    B[0] = 1.0
    for b in range(1, nb):
        np.multiply(B[b - 1], A[n - 1], out=B[b])
    return A, B


def harmonics(theta: ArrayLike, M: int) -> NDArray[np.complex128]:
    """exp(i·m·theta_j) for m = 1..M (rows) and every phase (columns): shape (M, N)."""
    th = np.asarray(theta, dtype=float).reshape(-1)
    if M * th.size <= _EXP_MAX:
        return np.exp(1j * (_harmonic_column(M) * th))  # np.outer's product, without its checks
    A, B = _powers(np.exp(1j * th), M)
    return (B[:, None, :] * A[None, :, :]).reshape(-1, th.size)[:M]


def order_parameters(theta: ArrayLike, M: int) -> NDArray[np.complex128]:
    """p_m = (1/N)·sum_j exp(i·m·theta_j) for m = 1..M: O(N·M)."""
    th = np.asarray(theta, dtype=float).reshape(-1)
    if M * th.size <= _EXP_MAX:
        # The mean as np.mean takes it (the sum, then a division by the count), without its
        # checks: a third of this function's cost for a small team.
        return np.exp(1j * (_harmonic_column(M) * th)).sum(axis=1) / th.size
    A, B = _powers(np.exp(1j * th), M)
    # sum_j B[b, j]·A[a, j] for every (b, a) is one small matrix product.
    return (B @ A.T).reshape(-1)[:M] / th.size


def potential(theta: ArrayLike, M: int, K: ArrayLike, *, p: ArrayLike | None = None) -> float:
    """The (M,N)-potential U^{M,N}(theta), Eq. (1), through the order parameters.

    U = sum_m K_m/(2m²N)·sum_k sum_j cos m(theta_k - theta_j) = sum_m K_m·N/(2m²)·|p_m|².
    ``p``: the order parameters of ``theta`` if already computed (order_parameters(theta, M)).
    """
    th = np.asarray(theta, dtype=float)
    p = order_parameters(th, M) if p is None else np.asarray(p)
    return potential_of_order(p, potential_weights(th.size, M, K))


def potential_weights(N: int, M: int, K: ArrayLike) -> Array:
    """K_m·N/(2m²) for m = 1..M: Eq. (1) is their sum weighted by |p_m|² (potential_of_order)."""
    m = _harmonic_numbers(M)
    return _gains(K, M) * N / (2.0 * m * m)


def potential_of_order(p: NDArray[np.complex128], weights: Array) -> float:
    """U of Eq. (1) from the order parameters ``p`` and ``potential_weights`` of the team: what
    potential() computes, for a caller that keeps the weights of a team's (N, M, K)."""
    return float((weights * (p.real**2 + p.imag**2)).sum())


def potential_gradient(theta: ArrayLike, M: int, K: ArrayLike) -> Array:
    """dU/dtheta_k for every k at once (gradient of Eq. 1) in O(N·M).

    dU/dtheta_k = -sum_m (K_m/m)·Im(conj(p_m)·exp(i·m·theta_k)).
    """
    th = np.asarray(theta, dtype=float)
    Kv = _gains(K, M)
    m = _harmonic_numbers(M)
    E = harmonics(th, M)  # (M, N)
    p = E.mean(axis=1)
    return -((Kv / m) @ (np.conj(p)[:, None] * E).imag)


@lru_cache(maxsize=256)
def _harmonic_numbers(M: int) -> Array:
    """1.0, 2.0, ..., M (read-only, cached)."""
    m = np.arange(1, M + 1, dtype=float)
    m.setflags(write=False)
    return m


@lru_cache(maxsize=256)
def _harmonic_column(M: int) -> Array:
    """_harmonic_numbers(M) as a column (M, 1), to multiply a row of phases into (M, N)."""
    return _harmonic_numbers(M)[:, None]


def potential_naive(theta: ArrayLike, M: int, K: ArrayLike) -> float:
    """Eq. (1) as printed: the O(N²·M) double sum (reference for tests and benchmarks)."""
    th = np.asarray(theta, dtype=float)
    N = th.size
    Kv = _gains(K, M)
    d = th[:, None] - th[None, :]
    return float(sum(Kv[m - 1] / (2.0 * m * m * N) * np.cos(m * d).sum() for m in range(1, M + 1)))


def potential_gradient_naive(theta: ArrayLike, M: int, K: ArrayLike) -> Array:
    """dU/dtheta_k by the double sum: -sum_m K_m/(m·N)·sum_j sin m(theta_k - theta_j)."""
    th = np.asarray(theta, dtype=float)
    N = th.size
    Kv = _gains(K, M)
    d = th[:, None] - th[None, :]
    g = np.zeros(N)
    for m in range(1, M + 1):
        g -= Kv[m - 1] / (m * N) * np.sin(m * d).sum(axis=1)
    return g


def _gains(K: ArrayLike, M: int) -> Array:
    Kv = np.asarray(K, dtype=float).reshape(-1)
    if Kv.size != M:
        raise ValueError(f"K has {Kv.size} gains, M = {M} needs {M}")
    return Kv


# ---------------------------------------------------------------------------------------------
# Polar state about the VL, Eq. (2)


def polar(rel_pos: ArrayLike, rel_vel: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """(r, theta, r_dot, theta_dot) of positions/velocities relative to the VL, Eq. (2)."""
    P = np.asarray(rel_pos, dtype=float)
    W = np.asarray(rel_vel, dtype=float)
    if P.ndim != 2 or W.ndim != 2:
        P, W = np.atleast_2d(P), np.atleast_2d(W)
    x, y = P[:, 0], P[:, 1]
    r = np.hypot(x, y)
    theta = np.arctan2(y, x)
    rs = np.maximum(r, R_MIN)
    r_dot = (x * W[:, 0] + y * W[:, 1]) / rs
    theta_dot = (x * W[:, 1] - y * W[:, 0]) / (rs * rs)
    return r, theta, r_dot, theta_dot


# ---------------------------------------------------------------------------------------------
# Control laws (3), (9), (11), (14) and the flight-simplified law of Section IV-B


def accelerations(
    X: ArrayLike,
    V: ArrayLike,
    X_vl: ArrayLike,
    V_vl: ArrayLike,
    A_vl: ArrayLike,
    *,
    M: int,
    K: ArrayLike,
    r0: float,
    omega0: float,
    gains: LawGains,
    constraint: tuple[int, float] | None = None,
    simplified: bool = False,
    agents: ArrayLike | None = None,
    polar_state: tuple[Array, Array, Array, Array] | None = None,
    p: ArrayLike | None = None,
) -> Array:
    """Accelerations of the agents ``agents`` (default all) of the team, Eqs. (3) and (11).

    ``A_vl`` is the VL's acceleration feed-forward: X_vl'' in (3)/(11), or u_d in (9)/(14) when
    the VL is the team's centre of mass. ``constraint = (j, theta_d)`` adds the phase constraint
    of Corollary 2.4 on agent j (an index into X). ``simplified`` selects the approximations of
    Section IV-B: u_r ~ -K_r(r-r0) - K_rdot·r_dot - |X_k'|·omega0 and
    u_theta ~ -(1/r)(K_theta·dU/dtheta_k + K_thetadot·(theta_dot_k - omega0)).
    Returns an array of shape (len(agents), 2).

    A caller that already has the polar state of Eq. (2) of the whole team about this VL
    (``polar(X - X_vl, V - V_vl)``) and its order parameters (``order_parameters(theta, M)``)
    passes them as ``polar_state`` and ``p``: the result is the same, without the O(N·M) again.
    """
    X = np.asarray(X, dtype=float)
    V = np.asarray(V, dtype=float)
    if polar_state is None:
        polar_state = polar(X - np.asarray(X_vl, dtype=float), V - np.asarray(V_vl, dtype=float))
    r_all, theta, r_dot_all, theta_dot_all = polar_state
    idx = np.arange(X.shape[0]) if agents is None else np.atleast_1d(np.asarray(agents))

    # Only the selected agents' gradient is needed, but p_m needs every phase: O(N·M).
    Kv = _gains(K, M)
    m = _harmonic_numbers(M)
    p = order_parameters(theta, M) if p is None else np.asarray(p)
    Ek = harmonics(theta[idx], M)
    dU: Any = -((Kv / m) @ (np.conj(p)[:, None] * Ek).imag)

    g = gains
    # Floats for one agent, arrays for several: the same formulas serve both.
    r: Any
    th: Any
    r_dot: Any
    th_dot: Any
    rs: Any
    cos: Callable[[Any], Any]
    sin: Callable[[Any], Any]
    if idx.size == 1:
        # One agent (the core's case): the same formulas on floats, which are the same IEEE
        # operations as numpy's (sin and cos included) at a tenth of the cost of 1-element arrays.
        k = int(idx[0])
        r, th, r_dot, th_dot = float(r_all[k]), float(theta[k]), float(r_dot_all[k]), float(theta_dot_all[k])
        rs = max(r, R_MIN)
        dU = float(dU[0])
        cos, sin = math.cos, math.sin
        speed = float(np.hypot(V[k, 0], V[k, 1])) if simplified else 0.0
    else:
        r, th, r_dot, th_dot = r_all[idx], theta[idx], r_dot_all[idx], theta_dot_all[idx]
        rs = np.maximum(r, R_MIN)
        cos, sin = np.cos, np.sin
        speed = np.hypot(V[idx, 0], V[idx, 1]) if simplified else 0.0
    dth = th_dot - omega0
    if simplified:
        u_r = -g.K_r * (r - r0) - g.K_rdot * r_dot - speed * omega0
        u_th = -(g.K_theta * dU + g.K_thetadot * dth) / rs
    else:
        u_r = -g.K_r * (r - r0) - g.K_rdot * r_dot - g.K_rtheta * r * (dth * dth) - r * (th_dot * th_dot)
        u_th = (
            -(g.K_theta * dU + g.K_thetadot * dth) / rs
            - (1.0 - g.K_rtheta) * r_dot * dth
            + 2.0 * r_dot * th_dot
        )
    if constraint is not None:
        j, theta_d = constraint
        pull = g.K_thetad * sin(theta[j] - theta_d) / rs
        u_th = u_th - (np.where(idx == j, pull, 0.0) if idx.size != 1 else (float(pull) if k == j else 0.0))
    # At the VL itself theta is atan2(0, 0): the tangential direction, and with it every
    # u_theta term (the phase constraint's pull most of all: a constant K_thetad/R_MIN towards
    # an arbitrary side), has no meaning. Fading u_theta by r/R_MIN below R_MIN makes the law
    # continuous at r = 0, where an agent alone (r0 = 0) sits: it then flies the VL's own
    # acceleration. r/rs is exactly 1.0 from R_MIN on, so nothing else changes.
    u_th = u_th * (r / rs)
    c, s = cos(th), sin(th)
    A = np.asarray(A_vl, dtype=float)
    if idx.size == 1:  # one row of floats: one array built rather than two columns written
        a0, a1 = A[:2].tolist()
        return np.array([[u_r * c - u_th * s + a0, u_r * s + u_th * c + a1]])
    out = np.empty((idx.size, 2))
    out[:, 0] = u_r * c - u_th * s + A[0]
    out[:, 1] = u_r * s + u_th * c + A[1]
    return out


TIE_EPS = 0.05  # rad: agents nearer than this in phase are told apart by their order


def tie_break(theta: ArrayLike, idx: ArrayLike, K_max: float) -> Array:
    """A push apart for agents in the same phase, added to dU/dtheta of the agents ``idx``.

    Not in the paper (its laws are :func:`accelerations`; the core adds this). Agents exactly in
    phase have the same gradient of Eq. (1), which is an equilibrium of the potential's maximum
    for the pair: identical aircraft that arrive together (the lockstep
    simulator's, two survivors of a kill in Phase 1) stayed stacked for good. Within
    ``TIE_EPS`` of another agent, the earlier one in the team's order is pushed ahead and the
    later one back, by K_max·(1 - |delta|/TIE_EPS)/10: nothing at TIE_EPS and beyond, so the
    patterns are unchanged.
    """
    th = np.asarray(theta, dtype=float)
    ks = np.atleast_1d(np.asarray(idx))
    d = (th[ks][:, None] - th[None, :] + math.pi) % (2.0 * math.pi) - math.pi
    near = np.clip(1.0 - np.abs(d) / TIE_EPS, 0.0, None)
    order = np.sign(ks[:, None] - np.arange(th.size)[None, :])  # -1: k is earlier than j
    return 0.1 * K_max * (near * order).sum(axis=1)


def tie_break_acceleration(r: float, theta: ArrayLike, k: int, K_max: float, K_theta: float) -> Array:
    """The tangential acceleration of agent ``k`` (at ``r`` from the VL) for :func:`tie_break`,
    as u_theta carries dU/dtheta in (3): -K_theta·tie/r along e_theta, faded to 0 at r -> 0."""
    th = np.asarray(theta, dtype=float)
    # Almost always no other agent is within TIE_EPS, and the push is exactly 0: a loop over the
    # phases as floats says so for a tenth of tie_break's array operations on a small team.
    th_k, two_pi = float(th[k]), 2.0 * math.pi
    if all(abs((th_k - t + math.pi) % two_pi - math.pi) >= TIE_EPS for j, t in enumerate(th.tolist()) if j != k):
        return np.zeros(2)
    tie = float(tie_break(th, [k], K_max)[0])
    if tie == 0.0:
        return np.zeros(2)
    u_th = -K_theta * tie / max(r, R_MIN) * min(r / R_MIN, 1.0)
    return u_th * np.array([-math.sin(th[k]), math.cos(th[k])])


def centre_of_mass(X: ArrayLike, V: ArrayLike) -> tuple[Array, Array]:
    """The VL of Eq. (8): the team's centre of mass and its velocity."""
    X = np.asarray(X, dtype=float)
    V = np.asarray(V, dtype=float)
    # The means as ndarray.mean takes them (sum, then divide by the count), without its checks.
    return X.sum(axis=0) / X.shape[0], V.sum(axis=0) / V.shape[0]


def law3(
    k: int, X: ArrayLike, V: ArrayLike, X_vl: ArrayLike, V_vl: ArrayLike, A_vl: ArrayLike,
    *, M: int, K: ArrayLike, r0: float, omega0: float, gains: LawGains,
) -> Array:
    """Eq. (3): agent k about a known VL trajectory (X_vl, V_vl, X_vl'')."""
    return accelerations(
        X, V, X_vl, V_vl, A_vl, M=M, K=K, r0=r0, omega0=omega0, gains=gains, agents=[k]
    )[0]


def law9(
    k: int, X: ArrayLike, V: ArrayLike, u_d: ArrayLike,
    *, M: int, K: ArrayLike, r0: float, omega0: float, gains: LawGains,
) -> Array:
    """Eq. (9): agent k about the VL at the centre of mass (8), with desired VL motion u_d."""
    X_vl, V_vl = centre_of_mass(X, V)
    return accelerations(
        X, V, X_vl, V_vl, u_d, M=M, K=K, r0=r0, omega0=omega0, gains=gains, agents=[k]
    )[0]


def law11(
    k: int, X: ArrayLike, V: ArrayLike, X_vl: ArrayLike, V_vl: ArrayLike, A_vl: ArrayLike,
    *, M: int, K: ArrayLike, r0: float, omega0: float, gains: LawGains, j: int, theta_d: float,
) -> Array:
    """Eq. (11): Eq. (3) with agent j's phase constrained to theta_d (Corollary 2.4)."""
    return accelerations(
        X, V, X_vl, V_vl, A_vl, M=M, K=K, r0=r0, omega0=omega0, gains=gains,
        constraint=(j, theta_d), agents=[k],
    )[0]


def law14(
    k: int, X: ArrayLike, V: ArrayLike, u_d: ArrayLike,
    *, M: int, K: ArrayLike, r0: float, omega0: float, gains: LawGains, j: int, theta_d: float,
) -> Array:
    """Eq. (14): the VL at the centre of mass with agent j's phase constrained (Cor. 2.5)."""
    X_vl, V_vl = centre_of_mass(X, V)
    return accelerations(
        X, V, X_vl, V_vl, u_d, M=M, K=K, r0=r0, omega0=omega0, gains=gains,
        constraint=(j, theta_d), agents=[k],
    )[0]


def law_flight(
    k: int, X: ArrayLike, V: ArrayLike, X_vl: ArrayLike, V_vl: ArrayLike, A_vl: ArrayLike,
    *, M: int, K: ArrayLike, r0: float, omega0: float, gains: LawGains,
    constraint: tuple[int, float] | None = None,
) -> Array:
    """The flight-simplified law of Section IV-B for agent k (VL given, or centre of mass)."""
    return accelerations(
        X, V, X_vl, V_vl, A_vl, M=M, K=K, r0=r0, omega0=omega0, gains=gains,
        constraint=constraint, simplified=True, agents=[k],
    )[0]


def lyapunov(
    X: ArrayLike, V: ArrayLike, X_vl: ArrayLike, V_vl: ArrayLike,
    *, M: int, K: ArrayLike, r0: float, omega0: float, gains: LawGains,
) -> float:
    """V^{M,N}(x), Eq. (5).

    U + 1/(2K_theta)·sum_k [K_r(r_k-r0)² + r_dot_k² + r_k²(theta_dot_k-omega0)²].
    """
    rel = np.asarray(X, dtype=float) - np.asarray(X_vl, dtype=float)
    r, theta, r_dot, th_dot = polar(rel, np.asarray(V, dtype=float) - np.asarray(V_vl, dtype=float))
    kin = gains.K_r * (r - r0) ** 2 + r_dot**2 + r**2 * (th_dot - omega0) ** 2
    return potential(theta, M, K) + float(kin.sum()) / (2.0 * gains.K_theta)


def phase_spread(theta: ArrayLike) -> float:
    """Largest angular distance (rad) of a phase from the team's circular mean."""
    th = np.asarray(theta, dtype=float)
    # The means and the maximum as the ndarray methods take them, without their checks.
    mean = math.atan2(float(np.sin(th).sum() / th.size), float(np.cos(th).sum() / th.size))
    return float(np.abs(np.angle(np.exp(1j * (th - mean)))).max())
