"""Lockstep simulator speed: simulated seconds per wall second for N = 3, 10, 100.

Targets (issue 5): >= 100x real time at N = 3, >= 5x at N = 100. The N = 3 row flies the whole
paper mission; larger teams fly the first simulated minutes (take-off and the waiting circle,
where every agent runs the full core each tick).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# Run as a script, bench/ comes first on sys.path and bench/sitl.py would shadow the sitl package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from onboard.mission import load  # noqa: E402
from sitl.sim import SimConfig, Simulation  # noqa: E402

PAPER = Path(__file__).resolve().parents[1] / "examples" / "paper.toml"
TARGETS = {3: 100.0, 100: 5.0}


def main(sizes: list[int], horizon: float) -> None:
    mission = load(PAPER)
    print(f"{'N':>5} {'sim s':>8} {'wall s':>8} {'x real time':>12}  target")
    for n in sizes:
        cfg = SimConfig(n=n, seed=0, max_time=1500.0 if n == 3 else horizon)
        sim = Simulation(mission, cfg)
        t0 = time.perf_counter()
        rec = sim.run()
        wall = time.perf_counter() - t0
        ratio = rec.sim_s / wall
        tgt = TARGETS.get(n)
        verdict = "" if tgt is None else (f">= {tgt:g}x {'PASS' if ratio >= tgt else 'FAIL'}")
        print(f"{n:>5} {rec.sim_s:>8.0f} {wall:>8.1f} {ratio:>12.1f}  {verdict}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 10, 100])
    ap.add_argument("--horizon", type=float, default=120.0, help="simulated seconds for N > 3")
    a = ap.parse_args()
    main(a.sizes, a.horizon)
