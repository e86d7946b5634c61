"""Link faults on the lockstep simulator: the paper's incoherent decisions reproduced with the
old rule (N follows whoever is heard), then fixed by the agreed team (onboard/agent/membership.py),
and a representative subset of the fault matrix (sitl/faultmatrix.py) held in numbers."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.agent.membership import Rules
from onboard.mission import load
from sitl.faultmatrix import BOUND, HEAL_BOUND_S, fault_times, reference, run_cell
from sitl.links import LinkPlan, parse_cut, parse_partition
from sitl.sim import SimConfig, simulate

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "paper.toml"
OLD = Rules(enabled=False)


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


def _window(rec, t1: float, t2: float) -> tuple[dict[int, set[int]], dict[int, set[int]], float]:
    """Each agent's N and phases over [t1, t2], and the largest distance between their VLs."""
    N: dict[int, set[int]] = {}
    ph: dict[int, set[int]] = {}
    vl: dict[float, list[tuple[float, float]]] = {}
    for r in rec.ticks:
        if t1 <= r[0] <= t2:
            N.setdefault(r[1], set()).add(int(r[21]))
            ph.setdefault(r[1], set()).add(int(r[2]))
            vl.setdefault(r[0], []).append((r[10], r[11]))
    spread = max(float(np.ptp(np.array(v), axis=0).max()) for v in vl.values() if len(v) > 1)
    return N, ph, spread


@functools.cache
def _triangle_cut(old: bool):
    """1 and 3 do not hear each other for 30 s of Phase 3 (79 s long), once the formation has
    spread to its radius; 2 hears both."""
    t = reference(load(PAPER))["transitions"]["3"] + 40.0
    plan = LinkPlan(cuts=(parse_cut(f"1>3@{t:g}-{t + 30:g}"), parse_cut(f"3>1@{t:g}-{t + 30:g}")))
    return t, simulate(load(PAPER), SimConfig(n=3, seed=0, links=plan, membership=OLD if old else None))


@pytest.mark.parametrize("old", [True, False])
def test_a_cut_between_1_and_3_in_phase_3(old):
    t, rec = _triangle_cut(old)
    ns, ph, spread = _window(rec, t + 2.0, t + 30.0)
    assert ph == {1: {3}, 2: {3}, 3: {3}}
    if old:  # the paper's failure: 1 and 3 fly N = 2 while 2 flies N = 3, about other VLs
        assert ns == {1: {2}, 2: {3}, 3: {2}} and spread > 20.0
    else:  # one team: N = 3 everywhere (3 is heard through 2), the VLs within a few metres
        # Measured 11.1 m (the old rule: 27.1 m). A ghost keeps its last offset from the VL,
        # which holds in a formed pattern; cut while the pattern still spreads (Phase 3 + 6 s)
        # the VLs drift 27.5 m apart, the old rule's figure: open (README, "Under faults").
        assert ns == {1: {3}, 2: {3}, 3: {3}} and spread < 15.0
        rep = rec.report()
        assert rep["completed"] and rep["healing"]["healing_s"] <= HEAL_BOUND_S


@pytest.mark.parametrize("old", [True, False])
def test_isolating_3_in_phase_2(mission, old):
    t0 = fault_times(mission)[2]
    t1 = t0 + 30.0
    plan = LinkPlan(partitions=(parse_partition(f"1,2|3@{t0:g}-{t1:g}"),))
    rec = simulate(mission, SimConfig(n=3, seed=0, links=plan, membership=OLD if old else None))
    entered3 = {s: next(pt for p, pt in h if p == 3) for s, h in rec.phases.items()}
    if old:
        # 3 synchronises with itself and enters Phase 3 alone; healed, 1 and 2 adopt its phase.
        assert t0 < entered3[3] < t1
        assert all(t1 <= entered3[s] < t1 + 1.0 for s in (1, 2))
        adopted = [e for e in rec.events if e["sysid"] in (1, 2) and "2 -> 3: adopted" in e["text"]]
        assert adopted
    else:
        ns, ph, _ = _window(rec, t0 + 1.0, t1)
        assert ph == {1: {2}, 2: {2}, 3: {2}} and ns == {1: {3}, 2: {3}, 3: {3}}
        # Together: within a tick or two, the peer rule spreading the first entry.
        assert max(entered3.values()) - min(entered3.values()) <= 0.2 and min(entered3.values()) > t1
        rep = rec.report()
        assert rep["completed"] and rep["healing"]["healing_s"] <= HEAL_BOUND_S
        assert rep["link_faults"] == [{"kind": "partition", "spec": f"1,2|3@{t0:g}-{t1:g}", "start": t0, "end": t1}]
        assert rep["membership"]["3"][-1][1] == 3  # N = 3 from Phase 1 on, the cut included
        assert all(m[0] < t0 for m in rep["membership"]["3"])


# (phase, fault): the bound on the time to re-form in Phase 4 (s, measured in the comment).
CELLS = {
    (3, "partition 2|1 30 s"): None,
    (3, "outage 10 s"): None,
    (4, "one-way cut 30 s"): 5.0,  # 0.0: nothing changed
    (4, "two survivors"): 45.0 + 30.0,  # 61.6: the 45 s hold-off, then N = 2
    (4, "rejoin after a 60 s cut"): 40.0,  # 24.1 from the heal: 3 dropped after 45 s, taken back
}


@pytest.mark.parametrize("phase,fault", list(CELLS))
def test_fault_matrix_cells(mission, phase, fault):
    c = run_cell(mission, phase, fault)
    assert c.ok, c.row()
    assert c.completed and c.excursion_m <= BOUND and c.min_separation_m >= mission.safety.min_separation
    assert len(set(c.final_phase.values())) == 1
    survivors = 2 if fault == "two survivors" else 3
    assert set(c.final_n.values()) == {survivors} and not c.outside
    if "survivors" not in fault:
        assert c.healing_s is not None and c.healing_s <= HEAL_BOUND_S
    if CELLS[phase, fault] is not None:
        assert c.reform_s is not None and c.reform_s <= CELLS[phase, fault]


def test_a_late_joiner_holds_and_the_formation_is_undisturbed(mission):
    t = fault_times(mission)[4]
    # 2 min on the last waypoint's circle after the route: the joiner, launched 80 s before the
    # route's end, has the time to climb and reach the waiting circle.
    joined = simulate(mission, SimConfig(n=4, seed=0, joins=((4, t),), max_time=1200.0, tail_s=120.0))
    alone = simulate(mission, SimConfig(n=4, seed=0, joins=((4, 5000.0),), max_time=1200.0, tail_s=120.0))
    rj, ra = joined.report(), alone.report()
    assert rj["completed"]
    # It took the team's phase but never its formation: N = 1, holding, no member counts it.
    assert [h[0] for h in joined.phases[4]] == [0, 4]
    assert {m[1] for m in rj["membership"]["4"]} == {1}
    assert all(m[1] == 3 for s in ("1", "2", "3") for m in rj["membership"][s] if m[0] > 100.0)
    dp = abs(rj["formation"]["pair_error_m"]["p95"] - ra["formation"]["pair_error_m"]["p95"])
    assert dp <= 0.5  # measured 0.02 m (0.350 against 0.334)
    t_, P = joined.positions()
    w = mission.waiting
    late = t_ >= rj["sim_s"] - 30.0
    r = np.hypot(*(P[late, 3, :2] - np.array(w.center.as_tuple())).T)
    assert np.all(np.abs(r - w.R0) <= 5.0)  # on the waiting circle, in its own layer
    assert rj["excursion_m"]["max_m"] <= BOUND and rj["min_separation_m"] >= mission.safety.min_separation


@pytest.mark.parametrize("flag,value,says", [
    ("--partition", "1,2@100-130", "a partition is GROUP|GROUP"),
    ("--cut", "1>9@100-130", "sysid 9, not in the team"),
    ("--outage", "130-100", "need 0 <= T1 < T2"),
])
def test_bad_link_faults_are_refused_in_one_line(tmp_path, flag, value, says):
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "sim", "--mission", str(PAPER), flag, value,
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and says in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
