"""Anti-collision by an artificial potential on horizontal distance (Section III-B).

Active only inside ``radius``: phi(d) = gain/2·(1/d - 1/radius)² for d < radius, zero beyond.
Its horizontal gradient is added to the coordination acceleration.

Which pairs: those less than ``vertical_margin`` apart in altitude, judged on their horizontal
distance. The paper's 3-D distance with a 15 m radius under 20 m layers never acted, while
altitude holds are good to a few metres: two aircraft a few metres apart vertically and 2 m
apart horizontally are a collision, not a separation. Pairs farther apart vertically are left
to the altitude layers each agent holds.

When: with velocities and ``horizon`` > 0 the potential is evaluated at the pair's horizontal
closest approach within ``horizon`` seconds on the current relative velocity (the present
distance if they are drawing apart). A fixed wing closing at 30 m/s crosses a 15 m radius in
half a second, less than its course response; the look-ahead turns it seconds before. Exactly
head-on the closest approach gives no side: each then turns right of its relative velocity,
which for the two of them is the same rule of the air, and pushes them apart.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from onboard.law.coordination import Array

D_MIN = 0.5  # m; the potential is singular at d = 0
_SIDE = 0.5  # m of rightward offset that gives a head-on closest approach its side
# Up to this many others, a loop over floats first tells whether any pair can act at all (almost
# never in flight): a tenth of the array operations' cost for a small team.
_FEW = 8


def _clear(p: np.ndarray, Q: np.ndarray, radius: float, vertical_margin: float, own_vel: ArrayLike | None,
           others_vel: ArrayLike | None, horizon: float) -> bool:
    """No pair of avoidance_acceleration is inside ``radius``: each closest approach is farther
    than radius + _SIDE (and a micrometre for the rounding), the bound of its side offset."""
    px, py, pz = p[:3].tolist()
    ahead = horizon > 0.0 and own_vel is not None and others_vel is not None
    if ahead:
        vo = np.asarray(own_vel, dtype=float).reshape(-1)
        W = np.asarray(others_vel, dtype=float)
        vx, vy = vo[:2].tolist()
        rows = W.reshape(-1, W.shape[-1])[:, :2].tolist()
    else:
        vx = vy = 0.0
        rows = [[0.0, 0.0]] * len(Q)
    bound = radius + _SIDE + 1e-6
    for (qx, qy, qz), (ux, uy) in zip(Q.tolist(), rows, strict=True):
        if not abs(qz - pz) < vertical_margin:
            continue
        cx, cy = px - qx, py - qy
        wx, wy = vx - ux, vy - uy
        w2 = wx * wx + wy * wy
        if ahead and w2 > 1e-6:
            t = min(max(-(cx * wx + cy * wy) / w2, 0.0), horizon)
            cx, cy = cx + wx * t, cy + wy * t
        if not cx * cx + cy * cy > bound * bound:
            return False
    return True


def avoidance_acceleration(
    own: ArrayLike, others: ArrayLike, radius: float, gain: float, *,
    vertical_margin: float = float("inf"), own_vel: ArrayLike | None = None,
    others_vel: ArrayLike | None = None, horizon: float = 0.0,
) -> Array:
    """Horizontal repulsion (m/s²) of agent at ``own`` (3,) from ``others`` (K, 3).

    ``own_vel`` (3,) or (2,) and ``others_vel`` (K, 3) or (K, 2) with ``horizon`` (s) > 0
    judge each pair at its closest approach within the horizon.
    """
    p = np.asarray(own, dtype=float).reshape(-1)
    Q = np.asarray(others, dtype=float).reshape(-1, 3)
    if Q.size == 0:
        return np.zeros(2)
    if len(Q) <= _FEW and _clear(p, Q, radius, vertical_margin, own_vel, others_vel, horizon):
        return np.zeros(2)
    near = np.abs(Q[:, 2] - p[2]) < vertical_margin
    if not np.any(near):
        return np.zeros(2)
    c = p[None, :2] - Q[near, :2]  # where the others are, seen from us (horizontal)
    if horizon > 0.0 and own_vel is not None and others_vel is not None:
        w = np.asarray(own_vel, dtype=float).reshape(-1)[None, :2] - \
            np.asarray(others_vel, dtype=float).reshape(-1, np.asarray(others_vel).shape[-1])[near, :2]
        w2 = np.add.reduce(w * w, axis=1)
        closing = w2 > 1e-6
        t = np.zeros(len(c))
        t[closing] = np.clip(-np.add.reduce(c[closing] * w[closing], axis=1) / w2[closing], 0.0, horizon)
        ahead = t > 0.0
        c = c + w * t[:, None]
        # Right of our relative velocity: (w_y, -w_x)/|w|; for the other it is the opposite.
        right = np.zeros_like(c)
        right[closing] = np.stack([w[closing, 1], -w[closing, 0]], axis=1) / np.sqrt(w2[closing])[:, None]
        c = c + np.where(ahead[:, None], _SIDE * right, 0.0)
    d = np.maximum(np.sqrt(np.add.reduce(c * c, axis=1)), D_MIN)
    active = d < radius
    if not np.any(active):
        return np.zeros(2)
    # -dphi/dd = gain·(1/d - 1/R)/d², along the unit vector away from the other agent.
    mag = gain * (1.0 / d[active] - 1.0 / radius) / d[active] ** 2
    push = (mag / d[active])[:, None] * c[active]
    return push.sum(axis=0)
