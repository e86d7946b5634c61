"""Anti-collision by an artificial potential on 3-D distance (Section III-B).

Active only inside ``radius``: phi(d) = gain/2·(1/d - 1/radius)² for d < radius, zero beyond.
Its horizontal gradient is added to the coordination acceleration; the vertical part is left to
the altitude layers each agent holds.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from onboard.coordination import Array

D_MIN = 0.5  # m; the potential is singular at d = 0


def avoidance_acceleration(own: ArrayLike, others: ArrayLike, radius: float, gain: float) -> Array:
    """Horizontal repulsion (m/s²) of agent at ``own`` (3,) from ``others`` (K, 3)."""
    p = np.asarray(own, dtype=float)
    Q = np.asarray(others, dtype=float).reshape(-1, 3)
    if Q.size == 0:
        return np.zeros(2)
    diff = p[None, :] - Q
    d = np.maximum(np.sqrt(np.add.reduce(diff * diff, axis=1)), D_MIN)  # np.linalg.norm's sum, less its overhead
    active = d < radius
    if not np.any(active):
        return np.zeros(2)
    # -dphi/dd = gain·(1/d - 1/R)/d², along the unit vector away from the other agent.
    mag = gain * (1.0 / d[active] - 1.0 / radius) / d[active] ** 2
    push = (mag / d[active])[:, None] * diff[active]
    return push[:, :2].sum(axis=0)
