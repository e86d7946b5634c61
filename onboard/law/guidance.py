"""Virtual-leader guidance: what the VL does in each phase (Table I, row "VL motion").

Phases 1-2: a fixed beacon X_c (no motion). Phase 3: the VL, at the team's centre of mass,
circles the waiting circle (u_d of Eq. 9/14). Phase 4: the VL leaves the circle at X_d and
tracks WP1, WP2, ... Pure functions of states and settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import ArrayLike

from onboard.law.coordination import Array, PlainGains, Vector, accelerations
from onboard.mission import Mission


@dataclass(frozen=True, slots=True)
class VirtualLeader:
    """The VL's position, velocity and acceleration (the feed-forward of Eqs. 3/9)."""

    pos: Array
    vel: Array
    acc: Array


def beacon(center: ArrayLike) -> VirtualLeader:
    """The fixed beacon X_c of Phases 1-2: no motion."""
    return VirtualLeader(np.asarray(center, dtype=float), np.zeros(2), np.zeros(2))


def circling_acceleration(
    pos: ArrayLike, vel: ArrayLike, center: ArrayLike, R0: float, omega0: float,
    K_r: float, K_v: float, a_max: float = float("inf"),
) -> Array:
    """u_d of Phase 3: drives a point onto the circle (center, R0) at angular speed omega0.

    It is law (3) for a team of one about the fixed centre: the same limit cycle (4), with
    K_r the radial stiffness and K_v both dampings (radial, and along-track through
    K_thetadot = K_v·R0², a time constant of 1/K_v on the speed).

    |u_d| is capped at ``a_max``: near the centre the along-track damping, divided by r and
    fed theta_dot ~ V/r, grows as 1/r² (a VL passing over the last waypoint once asked
    100 m/s² and tore the formation apart), and inside the circle it asks to slow down to
    omega0·r, below what a fixed wing can fly.
    """
    g = PlainGains(K_r=K_r, K_rdot=2.0 * math.sqrt(K_r), K_rtheta=0.0, K_theta=0.0,
                   K_thetadot=K_v * R0 * R0, K_thetad=0.0)
    u = accelerations(
        np.asarray(pos, dtype=float)[None, :], np.asarray(vel, dtype=float)[None, :],
        center, np.zeros(2), np.zeros(2), M=1, K=[0.0], r0=R0, omega0=omega0, gains=g,
    )[0]
    n = float(np.hypot(u[0], u[1]))
    return u * (a_max / n) if n > a_max else u


def orbit_acceleration(
    pos: ArrayLike, vel: ArrayLike, center: ArrayLike, R0: float, direction: float, V0: float,
    K_v: float, a_max: float = float("inf"),
) -> Array:
    """u_d of the route's end: hold the circle (center, R0) at speed V0 by a vector field.

    The desired velocity is V0 along the circle's tangent, turned inwards by
    atan((r - R0)/R0) (45 deg at R0 beyond the circle, 90 deg far out): it never asks for
    less than V0, so the formation's members are not pinned at the airspeed floor, and the
    turn it needs on the circle, V0²/R0, is fed forward, so that ``a_max`` near that steady
    need still leaves room to correct. circling_acceleration with its cap at the steady
    need wandered 60-125 m outside the circle for as long as the team circled there.
    """
    p = np.asarray(pos, dtype=float)
    v = np.asarray(vel, dtype=float)
    rel = p - np.asarray(center, dtype=float)
    r = float(np.hypot(rel[0], rel[1]))
    if r < 1e-6:
        e_r = np.array([1.0, 0.0])
    else:
        e_r = rel / r
    e_t = direction * np.array([-e_r[1], e_r[0]])
    chi = math.atan((r - R0) / R0)
    desired = V0 * (math.cos(chi) * e_t - math.sin(chi) * e_r)
    # The turn at the circle's rate V0/R0, whatever the speed: perpendicular to the velocity.
    ff = direction * (V0 / R0) * np.array([-v[1], v[0]])
    u = ff + K_v * (desired - v)
    n = float(np.hypot(u[0], u[1]))
    return u * (a_max / n) if n > a_max else u


def waypoint_acceleration(pos: ArrayLike, vel: ArrayLike, target: ArrayLike, V0: float,
                          K_v: float, a_max: float = float("inf")) -> Array:
    """u_d of Phase 4: steer the VL's velocity to V0 towards the target waypoint.

    |u_d| is capped at ``a_max``: the formation turns as a rigid body, so its outer member
    needs (1 + r0·omega/V0) times the VL's speed, and a VL turning as hard as one aircraft
    could would tear the formation apart at every waypoint.
    """
    # On floats: the same IEEE operations as on 2-element arrays, at a fraction of their cost
    # (np.hypot kept: math.hypot rounds differently).
    px, py = np.asarray(pos, dtype=float).tolist()
    tx, ty = np.asarray(target, dtype=float).tolist()
    vx, vy = np.asarray(vel, dtype=float).tolist()
    dx, dy = tx - px, ty - py
    dist = float(np.hypot(dx, dy))
    if dist > 1e-6:
        ux, uy = K_v * (dx / dist * V0 - vx), K_v * (dy / dist * V0 - vy)
    else:
        ux, uy = K_v * (0.0 - vx), K_v * (0.0 - vy)
    n = float(np.hypot(ux, uy))
    if n > a_max:
        ux, uy = ux * (a_max / n), uy * (a_max / n)
    return np.array([ux, uy])


def departure_point(center: ArrayLike, R0: float, direction: float, wp1: ArrayLike) -> Array:
    """X_d: the point of the circle whose tangent, in the circling direction, passes through WP1.

    With WP1 at distance D > R0 from the centre in direction phi, the tangent points are at
    phi ± acos(R0/D); counter-clockwise circling (direction +1) leaves from phi - acos(R0/D).
    """
    c = np.asarray(center, dtype=float)
    w = np.asarray(wp1, dtype=float) - c
    D = float(np.hypot(w[0], w[1]))
    if D <= R0:
        raise ValueError(f"WP1 is {D:.1f} m from the centre, not outside R0 = {R0}")
    phi = math.atan2(w[1], w[0]) - direction * math.acos(R0 / D)
    return c + R0 * np.array([math.cos(phi), math.sin(phi)])


def arc_to(center: ArrayLike, pos: Vector, target: Vector, direction: float) -> float:
    """Angle (rad, in [0, 2pi)) still to fly along the circle from pos to target."""
    c = np.asarray(center, dtype=float)
    a = math.atan2(pos[1] - c[1], pos[0] - c[0])
    b = math.atan2(target[1] - c[1], target[0] - c[0])
    return (direction * (b - a)) % (2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class RouteProgress:
    """Which waypoint the VL tracks, and whether the route is done."""

    index: int
    done: bool


def route_progress(vl_pos: Vector, waypoints: list[tuple[float, float]] | tuple, index: int,
                   acceptance_radius: float) -> RouteProgress:
    """Advance to the next waypoint once the VL is within the acceptance radius of the current."""
    n = len(waypoints)
    if index >= n:
        return RouteProgress(n, True)
    wp = waypoints[index]
    if math.hypot(vl_pos[0] - wp[0], vl_pos[1] - wp[1]) <= acceptance_radius:
        index += 1
    return RouteProgress(index, index >= n)


# ---------------------------------------------------------------------------------------------
# The mission area: where a flight of this mission has any business being


@dataclass(frozen=True, slots=True)
class MissionArea:
    """A union of discs (centre, radius) and of legs ``width`` wide either side, in ENU metres.

    ``distance`` is 0 inside and the horizontal distance to the nearest part outside; the
    confinement check bounds it by the aircraft's turn radius plus a stated margin.
    """

    discs: Array  # (D, 3): east, north, radius
    segments: Array  # (S, 4): east, north of the start, east, north of the end
    width: float = 0.0

    def distance(self, points: ArrayLike) -> Array:
        """Distance (m) of each horizontal point (K, 2) from the area; 0 inside."""
        P = np.asarray(points, dtype=float).reshape(-1, 2)
        best = np.full(len(P), np.inf)
        if len(self.discs):
            c, rad = self.discs[:, :2], self.discs[:, 2]
            d = np.hypot(P[:, None, 0] - c[None, :, 0], P[:, None, 1] - c[None, :, 1]) - rad[None, :]
            best = np.minimum(best, d.min(axis=1))
        if len(self.segments):
            a, b = self.segments[:, :2], self.segments[:, 2:]
            ab = b - a
            L2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
            ap = P[:, None, :] - a[None, :, :]
            u = np.clip((ap * ab[None, :, :]).sum(axis=2) / L2[None, :], 0.0, 1.0)
            q = ap - u[:, :, None] * ab[None, :, :]
            best = np.minimum(best, np.hypot(q[..., 0], q[..., 1]).min(axis=1) - self.width)
        return np.maximum(best, 0.0)


def mission_area(mission: Mission) -> MissionArea:
    """The area of ``mission``: the waiting disc (X_c, R0), WP0's loiter disc, the legs X_d -> WP1 -> ... ->
    WPn, and a disc of R0 about every waypoint (the team circles the last at the end; a lone
    survivor under safety.lone = "hold" circles the one it was flying to).

    Everything is widened by the r0 of the whole team's formation (Table I), the largest any
    part of it flies about its VL.
    """
    w = mission.waiting
    wps = [p.as_tuple() for p in mission.route.waypoints]
    xd = departure_point(w.center.as_tuple(), w.R0, w.direction, wps[0])
    r0 = mission.formation_radius(mission.team.n)
    # WP0 with the circle of R0 the autopilot loiters there: the take-off ends on it, and an
    # aircraft whose daemon died goes back to it (the guided point of docs/design.md).
    discs = [(w.center.east, w.center.north, w.R0 + r0), (w.wp0.east, w.wp0.north, w.R0 + r0)]
    discs += [(e, n, w.R0 + r0) for e, n in wps]
    legs = [(float(xd[0]), float(xd[1]), *wps[0])] + [(*a, *b) for a, b in pairwise(wps)]
    return MissionArea(np.array(discs, dtype=float), np.array(legs, dtype=float).reshape(-1, 4), r0)


def turn_radius(speed: float, max_lateral_accel: float) -> float:
    """Radius (m) of a coordinated turn at ``speed`` at the bank limit: V²/(g·tan(bank))."""
    return speed * speed / max_lateral_accel
