"""What a run directory holds: written by ``vl-sitl sim``/``demo`` (sitl/report.py, sitl/truth.py,
the daemon's tick log), read by ``vl-gcs report`` (gcs/report.py).

Here, in the package both sides may import, so that writer and reader cannot drift apart; the
meaning of each field is in docs/design.md ("Interfaces others rely on").
"""

from __future__ import annotations

from typing import Final

REPORT_JSON: Final[str] = "report.json"
TRUTH_CSV: Final[str] = "truth.csv"
TICKS_CSV: Final[str] = "ticks.csv"

#: truth.csv: the true positions at 10 Hz, what the formation is judged from (t in s since start).
TRUTH_COLUMNS: Final[tuple[str, ...]] = ("t", "sysid", "lat", "lon", "alt_m")

#: ticks.csv and the daemons' ticks-<sysid>.csv: one row per agent tick (onboard/adapters/ticklog.py).
TICK_COLUMNS: Final[tuple[str, ...]] = (
    "t", "sysid", "phase", "epoch", "flags", "x", "y", "z", "vx", "vy", "vl_x", "vl_y", "r", "r0",
    "potential", "potential_min", "acc_x", "acc_y", "cmd_airspeed", "cmd_course", "cmd_alt", "N", "M",
    "airspeed", "roll", "cmd_roll", "turn_eff", "team", "heard",
)

#: The top-level keys of report.json, in the order the writer puts them.
REPORT_KEYS: Final[tuple[str, ...]] = (
    "n", "completed", "geometry", "sim_s", "wall_s", "transitions", "formation", "min_separation_m",
    "min_separation_horizontal_m", "excursion_m", "held", "potential", "rejected", "bus", "agents",
    "link_faults", "membership", "healing", "events",
)

#: report.json "geometry": what a plot of the flight needs of the mission (ENU m about "origin").
GEOMETRY_KEYS: Final[tuple[str, ...]] = (
    "origin", "beacon", "R0", "omega0", "wp0", "waypoints", "d0", "r0", "safety_m", "sysids",
)
