"""The fault matrix: every fault in every phase, on the lockstep simulator.

Each cell flies the paper mission (deterministic for seed 0) with one fault 30 s into a phase of
the undisturbed flight (mid-phase if that phase is shorter), and is judged from the truth:

- the mission completes, or ends in the defined safe behaviour (a lone survivor holding);
- no fly-away: the excursion from the mission area stays within ``BOUND`` (the turn radius at
  the envelope's maximum airspeed plus 10 m, as tests/sim/test_sim_safety.py holds it);
- the minimum separation (3-D) stays at or above ``safety.min_separation``;
- after a link fault ends, the team is one (one phase, one agreed team, one VL within 1 m)
  within ``HEAL_BOUND_S``; after a loss, the survivors fly as one team of the survivors.

``bench/faults.py`` prints the whole matrix; tests/sim/test_sim_faults.py asserts a subset.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.mission import Mission
from sitl.links import Cut, LinkPlan, Partition, Window
from sitl.sim import SimConfig, simulate

BOUND = 60.0  # m, as tests/sim/test_sim_safety.py
REFORM_TOL_M = 1.0  # pair error within which the formation is re-formed
HEAL_BOUND_S = 5.0  # s from the end of a link fault to one team (measured: 0.0-0.1 s on this mission)
FAULTS = ("lone survivor", "two survivors", "partition 2|1 30 s", "one-way cut 30 s", "outage 10 s",
          "late joiner", "rejoin after a 60 s cut")


@functools.cache
def reference(mission: Mission) -> dict[str, Any]:
    """The report of the undisturbed seed-0 flight (simulated once per mission)."""
    return simulate(mission, SimConfig(n=3, seed=0)).report()


def fault_times(mission: Mission) -> dict[int, float]:
    """30 s into each phase of the undisturbed seed-0 flight, or mid-phase if it is shorter."""
    rep = reference(mission)
    tr = {int(k): v for k, v in rep["transitions"].items()}
    ends = {1: tr[2], 2: tr[3], 3: tr[4], 4: rep["sim_s"] - 20.0}
    return {p: min(tr[p] + 30.0, 0.5 * (tr[p] + ends[p])) for p in (1, 2, 3, 4)}


def config(fault: str, t: float) -> SimConfig:
    """The simulation of one cell: ``fault`` at ``t``."""
    # 2 min circling the last waypoint after the route: a formation re-forming late has the time.
    base: dict[str, Any] = {"n": 3, "seed": 0, "max_time": 1200.0, "tail_s": 120.0}
    if fault == "lone survivor":
        return SimConfig(**base, kills=((1, t), (2, t)))
    if fault == "two survivors":
        return SimConfig(**base, kills=((1, t),))
    if fault == "partition 2|1 30 s":
        return SimConfig(**base, links=LinkPlan(partitions=(Partition((frozenset({1, 2}), frozenset({3})),
                                                                      Window(t, t + 30.0)),)))
    if fault == "one-way cut 30 s":
        return SimConfig(**base, links=LinkPlan(cuts=(Cut(1, 3, Window(t, t + 30.0)),)))
    if fault == "outage 10 s":
        return SimConfig(**base, links=LinkPlan(outages=(Window(t, t + 10.0),)))
    if fault == "late joiner":
        return SimConfig(**{**base, "n": 4}, joins=((4, t),))
    if fault == "rejoin after a 60 s cut":
        return SimConfig(**base, links=LinkPlan(partitions=(Partition((frozenset({1, 2}), frozenset({3})),
                                                                      Window(t, t + 60.0)),)))
    raise ValueError(f"unknown fault {fault!r}")


@dataclass(frozen=True)
class Cell:
    phase: int
    fault: str
    t: float
    completed: bool
    held: bool
    excursion_m: float
    min_separation_m: float
    healing_s: float | None  # link faults: end of the fault to one team
    reform_s: float | None  # Phase 4: from the loss (or the end of the link fault) to re-formed (reformed_after)
    final_n: dict[int, int]  # each agent's N at the end
    final_phase: dict[int, int]
    outside: frozenset[int]  # holding outside the team at the end (shown "1h")
    p95_m: float | None
    wall_s: float
    ok: bool
    why: str

    def row(self) -> str:
        heal = "-" if self.healing_s is None else f"{self.healing_s:.1f}"
        reform = "-" if self.reform_s is None else f"{self.reform_s:.1f}"
        p95 = "-" if self.p95_m is None else f"{self.p95_m:.2f}"
        end = "completed" if self.completed else "held" if self.held else "NOT ENDED"
        ns = ",".join(f"{n}{'h' if s in self.outside else ''}" for s, n in sorted(self.final_n.items()))
        verdict = "ok" if self.ok else "FAIL " + self.why
        return (f"{self.phase:>5} {self.fault:<24} {self.t:>6.0f} {end:<10} {self.excursion_m:>6.1f} "
                f"{self.min_separation_m:>6.1f} {heal:>6} {reform:>8} {ns:>8} {p95:>6} {verdict}")


HEADER = (f"{'phase':>5} {'fault':<24} {'at s':>6} {'end':<10} {'exc m':>6} {'sep m':>6} {'heal s':>6} "
          f"{'reform s':>8} {'final N':>8} {'p95 m':>6} verdict")


def run_cell(mission: Mission, phase: int, fault: str) -> Cell:
    t = fault_times(mission)[phase]
    t0 = time.perf_counter()
    rec = simulate(mission, config(fault, t))
    wall = time.perf_counter() - t0
    rep: dict[str, Any] = rec.report()
    t_end = rec.ticks[-1][0]
    last = {row[1]: row for row in rec.ticks if row[0] == t_end}  # the agents still flying
    outside = {row[1] for row, held in zip(rec.ticks, rec.tick_holding, strict=True) if row[0] == t_end and held}
    final_n = {s: int(r[21]) for s, r in last.items()}
    final_phase = {s: int(r[2]) for s, r in last.items()}
    heal = rep["healing"]["healing_s"] if rep["healing"] else None
    reform = None
    if phase == 4 and fault not in ("lone survivor", "late joiner"):
        t_event = rep["healing"]["healed_at"] if rep["healing"] else t
        reform = reformed_after(rec, t_event)
    why = []
    if not (rep["completed"] or rep["held"]):
        why.append("not ended")
    if rep["excursion_m"]["max_m"] > BOUND:
        why.append("fly-away")
    if rep["min_separation_m"] < mission.safety.min_separation:
        why.append("separation")
    if rep["healing"] and (heal is None or heal > HEAL_BOUND_S):
        why.append("not healed")
    # One team of everyone flying, less those holding outside it (a joiner; a member dropped
    # by the hold-off and heard again far from the team), which hold on the waiting circle.
    team = len(last) - len(outside)
    if team and any(n != team for s, n in final_n.items() if s not in outside):
        why.append("teams")
    if len(set(final_phase.values())) != 1:
        why.append("phases")
    return Cell(phase, fault, t, bool(rep["completed"]), bool(rep["held"]), float(rep["excursion_m"]["max_m"]),
                float(rep["min_separation_m"]), heal, reform, final_n, final_phase, frozenset(outside),
                rep["formation"]["pair_error_m"]["p95"], wall, not why, " ".join(why))


def reformed_after(rec: Any, t_event: float, tol: float = REFORM_TOL_M, dwell_s: float = 10.0) -> float | None:
    """Seconds from ``t_event`` until, after the last change of any agent's team from then on
    (the hold-off dropping a lost member, a member taken back), every neighbour pair of the
    live team has been within ``tol`` of d0 for ``dwell_s`` (from the truth); None if never."""
    changes = [m[0] for hist in rec.membership().values() for m in hist if m[0] >= t_event]
    t_change = max(changes, default=t_event)
    times, pairs, _ = rec.formation_series(t_change)
    since = None
    for t, e in zip(times, pairs, strict=True):
        if len(e) and float(np.max(e)) <= tol:
            since = since if since is not None else t
            if t - since >= dwell_s:
                return round(float(since) - t_event, 1)
        else:
            since = None
    return None
