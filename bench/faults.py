"""The fault matrix: every fault in phases 1-4 on the lockstep simulator, with its figures.

Columns: when the fault starts (s), how the flight ended (completed, or held: a lone survivor
circling under safety.lone = "hold"), the largest excursion from the mission area (m, bound 60),
the least 3-D separation (m; safety.min_separation is 8 in paper.toml), the time from the end of a link fault
to one team (s: one phase, one agreed team, one VL within 1 m), each live agent's N at the end
("h": holding outside the team on the waiting circle),
the time from a loss (or the end of a link fault) in Phase 4 until,
after the last change of any team, every pair has kept within 1 m of d0 for 10 s (s),
the phase-4 pair error p95 (m) and the verdict. Run: `python bench/faults.py [--phase P] [--fault F]`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# Run as a script, bench/ comes first on sys.path and bench/sitl.py would shadow the sitl package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from onboard.mission import load  # noqa: E402
from sitl.faultmatrix import FAULTS, HEADER, run_cell  # noqa: E402

PAPER = Path(__file__).resolve().parents[1] / "examples" / "paper.toml"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--phase", type=int, action="append", choices=(1, 2, 3, 4))
    p.add_argument("--fault", action="append", choices=FAULTS)
    args = p.parse_args()
    mission = load(PAPER)
    t0 = time.perf_counter()
    print(HEADER)
    bad = 0
    for phase in args.phase or (1, 2, 3, 4):
        for fault in args.fault or FAULTS:
            c = run_cell(mission, phase, fault)
            bad += not c.ok
            print(c.row(), flush=True)
    print(f"{bad} cell(s) failed; {time.perf_counter() - t0:.0f} s")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
