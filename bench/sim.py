"""Lockstep simulator speed: simulated seconds per wall second for N = 3, 10, 100.

Targets (docs/design.md, "Performance targets"): >= 100x real time at N = 3, >= 5x at N = 100.
The N = 3 row flies the whole
paper mission. Larger teams fly the paper mission scaled to their size -- altitude layers 3 m
apart (so that take-off is over in about a minute) and a waiting circle long enough for 20 m
between neighbours -- for ``--horizon`` simulated seconds, most of them on the waiting circle,
where every agent runs the full O(N·M) core each tick. The last column says how many of the
agent-ticks were past take-off, i.e. what the figure measures.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

# Run as a script, bench/ comes first on sys.path and bench/sitl.py would shadow the sitl package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from dataclasses import replace  # noqa: E402

from onboard.mission import Altitudes, Mission, Point, load  # noqa: E402
from sitl.sim import SimConfig, Simulation  # noqa: E402

PAPER = Path(__file__).resolve().parents[1] / "examples" / "paper.toml"
TARGETS = {3: 100.0, 100: 5.0}


def scaled(mission: Mission, n: int) -> Mission:
    """The paper mission for a team of n: thin layers, a circle with room for everyone."""
    w = mission.waiting
    R0 = max(w.R0, 20.0 * n / (2 * math.pi))
    c = w.center
    wait = replace(w, R0=R0, omega0=w.direction * w.V0 / R0, wp0=Point(c.east, c.north - R0))
    route = replace(mission.route, waypoints=tuple(Point(p.east + R0, p.north) for p in mission.route.waypoints))
    return replace(mission, waiting=wait, route=route, altitudes=Altitudes(mission.altitudes.base, 3.0))


def main(sizes: list[int], horizon: float) -> None:
    paper = load(PAPER)
    print(f"{'N':>5} {'sim s':>8} {'wall s':>8} {'x real time':>12}  {'past take-off':>13}  target")
    for n in sizes:
        mission = paper if n == 3 else scaled(paper, n)
        cfg = SimConfig(n=n, seed=0, max_time=1500.0 if n == 3 else horizon)
        sim = Simulation(mission, cfg)
        t0 = time.perf_counter()
        rec = sim.run()
        wall = time.perf_counter() - t0
        ratio = rec.sim_s / wall
        tgt = TARGETS.get(n)
        verdict = "" if tgt is None else (f">= {tgt:g}x {'PASS' if ratio >= tgt else 'FAIL'}")
        past = sum(1 for r in rec.ticks if r[2] >= 1) / max(len(rec.ticks), 1)
        print(f"{n:>5} {rec.sim_s:>8.0f} {wall:>8.1f} {ratio:>12.1f}  {past:>12.0%}  {verdict}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 10, 100])
    ap.add_argument("--horizon", type=float, default=400.0, help="simulated seconds for N > 3")
    a = ap.parse_args()
    main(a.sizes, a.horizon)
