"""The whole mission of Section III on the lockstep simulator, judged from the true positions."""

from __future__ import annotations

import numpy as np
import pytest
from support import PAPER

from onboard.agent.phases import Phase
from onboard.mission import load
from sitl.sim import SimConfig, Simulation, simulate


@pytest.fixture(scope="module")
def mission():
    return load(PAPER)


def _agent_phases(rec) -> dict[int, list[int]]:
    return {s: [p for p, _ in h] for s, h in rec.phases.items()}


def test_paper_mission_calm(mission, tmp_path):
    rec = simulate(mission, SimConfig(n=3, seed=1))
    rep = rec.write(tmp_path)
    assert rep["completed"]
    tr = rep["transitions"]
    assert tr["1"] < tr["2"] < tr["3"] < tr["4"]
    for phases in _agent_phases(rec).values():
        assert phases == [0, 1, 2, 3, 4]  # in order, none skipped, none repeated
    assert rep["formation"]["pair_error_m"]["p95"] <= 1.0
    assert rep["min_separation_m"] >= mission.safety.min_separation
    # The potential reached its pattern minimum in every coordination phase (Fig. 8).
    for p in ("1", "3"):
        assert rep["potential"][p]["final"] - rep["potential"][p]["minimum"] <= mission.transitions.potential_eps
    # Phase 2 ends on the synchronisation spread (12 deg), within 5 % of the sync minimum.
    assert rep["potential"]["2"]["final"] - rep["potential"]["2"]["minimum"] <= 0.05 * 1.5
    assert (tmp_path / "truth.csv").stat().st_size > 0


def test_paper_mission_gps_noise(mission):
    rep = simulate(mission, SimConfig(n=3, seed=2, gps_noise=1.5)).report()
    assert rep["completed"]
    assert rep["formation"]["pair_error_m"]["p95"] <= 2.5


@pytest.mark.parametrize("n", [5, 8])
def test_larger_teams_complete(mission, n):
    rep = simulate(mission, SimConfig(n=n, seed=3)).report()
    assert rep["completed"], rep["transitions"]
    assert rep["min_separation_m"] >= mission.safety.min_separation


def test_member_killed_in_phase3_rest_reform(mission):
    probe = simulate(mission, SimConfig(n=3, seed=1))
    t3 = probe.transitions()["3"]
    kill_at = t3 + 20.0
    rec = simulate(mission, SimConfig(n=3, seed=1, kills=((3, kill_at),)))
    assert rec.completed
    # The lost member keeps its slot as a ghost for the hold-off (45 s; the phase waits), then
    # the two re-form: under 2 m from 30 s after that drop (measured: under 1 m from 24 s).
    dropped = max(h[0] for h in rec.membership()["1"])
    assert kill_at + 40.0 <= dropped <= kill_at + 50.0
    times, pairs, _ = rec.formation_series(kill_at)
    settle = np.array([p.max() for p, t in zip(pairs, times, strict=True) if dropped + 30 <= t <= dropped + 60])
    assert settle.size > 0 and np.percentile(settle, 95) <= 2.0
    last = rec.ticks[-1]
    assert last[21] == 2  # the survivors fly as a team of N = 2


def test_member_joining_in_phase1_splay_reforms(mission):
    rec = simulate(mission, SimConfig(n=4, seed=4, joins=((4, 60.0),)))
    rep = rec.report()
    # The team reached the splay of all four before the go.
    rows = [r for r in rec.ticks if r[2] == Phase.WAIT and r[21] == 4]
    assert rows, "no tick saw the 4-member team in phase 1"
    assert min(r[14] - r[15] for r in rows) <= mission.transitions.potential_eps
    assert rep["completed"]


def test_lossy_slow_bus_agreement(mission):
    rec = simulate(mission, SimConfig(n=3, seed=5, loss=0.2, latency_ms=200.0, jitter_ms=50.0))
    rep = rec.report()
    assert rep["completed"]
    assert rep["bus"]["lost"] > 0
    # No agent is ever more than one phase ahead of any live peer (same tick).
    by_t: dict[float, list[int]] = {}
    for r in rec.ticks:
        by_t.setdefault(r[0], []).append(r[2])
    assert max(max(v) - min(v) for v in by_t.values()) <= 1


def test_abort_in_phase_3_returns_the_team_to_the_phase_1_splay(mission, tmp_path):
    sim = Simulation(mission, SimConfig(n=3, seed=2, abort_in_phase=3))
    rec = sim.run()
    rep = rec.write(tmp_path)
    t_abort = sim.aborted_at
    assert t_abort is not None
    # Every agent went 3 -> 1 at the abort, within a tick of each other.
    for sysid, hist in rec.phases.items():
        back = [t for (p, t), (q, _) in zip(hist[1:], hist[:-1], strict=True) if p == 1 and q == 3]
        assert len(back) == 1 and abs(back[0] - t_abort) <= 0.3, (sysid, hist)
    # The splay re-forms on the waiting circle, judged from the truth: 120 deg apart, at R0.
    t, P = rec.positions()
    w = mission.waiting
    ready: dict[float, set[int]] = {}
    for r in rec.ticks:
        if r[0] > t_abort and r[2] == 1 and r[4] & 4:
            ready.setdefault(r[0], set()).add(r[1])
    all_ready = [tt for tt, who in sorted(ready.items()) if len(who) == 3]
    assert all_ready, "the team never became ready again after the abort"
    i = int(np.searchsorted(t, all_ready[0]))
    rel = P[i, :, :2] - np.array(w.center.as_tuple())
    radius = np.hypot(*rel.T)
    assert np.all(np.abs(radius - w.R0) <= 5.0)
    ang = np.sort(np.arctan2(rel[:, 1], rel[:, 0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    assert np.all(np.abs(np.degrees(gaps) - 120.0) <= 15.0)
    # A fresh go after the abort: the mission is then flown to the end.
    assert rep["completed"]
