"""One row per agent tick: the record the flight reports are drawn from.

The daemon writes these rows to its tick log and the lockstep simulator keeps them in its
flight record, so a report reads the same columns whichever produced the flight.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from protocol.report_schema import TICK_COLUMNS

__all__ = ["TICK_COLUMNS", "tick_row"]


def tick_row(now: float, sysid: int, own: Any, tick: Any) -> tuple:
    """The row of ``TICK_COLUMNS`` for one ``core.Tick`` of agent ``sysid`` with state ``own``."""
    d = tick.decision
    c = tick.command
    members = d.setting.members
    k = members.index(sysid) if sysid in members else 0
    if len(d.team_pos):
        (x, y), (vx, vy) = d.team_pos[k].tolist(), d.vl.pos[:2].tolist()
        r = float(np.hypot(x - vx, y - vy))  # np.hypot: math.hypot rounds differently
    else:
        r = math.nan
    return (
        round(now, 2), sysid, int(d.phase), d.epoch, int(d.flags), own.pos[0], own.pos[1], own.pos[2],
        own.vel[0], own.vel[1], float(d.vl.pos[0]), float(d.vl.pos[1]), r, d.setting.r0,
        d.potential, d.potential_min, float(tick.acc[0]), float(tick.acc[1]),
        c.airspeed if c else math.nan, c.course_deg if c else math.nan, c.altitude if c else math.nan,
        d.setting.N, d.setting.M,
        own.airspeed, math.degrees(own.roll) if own.roll is not None else math.nan,
        math.degrees(c.roll) if c else math.nan, tick.turn_eff,
        -1 if d.team_mask is None else d.team_mask, -1 if d.heard_mask is None else d.heard_mask,
    )
