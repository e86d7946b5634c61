"""The flight record and report.json / truth.csv / ticks.csv (formats in docs/design.md).

Formation precision is judged from the simulator's true positions, never from the
controller's own estimate.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from onboard.adapters.ticklog import tick_row
from onboard.law.guidance import mission_area, turn_radius
from onboard.mission import Mission
from protocol.errors import REASONS
from protocol.report_schema import REPORT_JSON, TICK_COLUMNS, TICKS_CSV, TRUTH_COLUMNS, TRUTH_CSV


def neighbour_errors(P: np.ndarray, d0: float) -> np.ndarray:
    """|d_ij - d0| for the polygon neighbours of horizontal positions P (N, 2).

    Neighbours are consecutive around the centre of mass; a team of two has one pair.
    """
    n = len(P)
    if n < 2:
        return np.zeros(0)
    c = P.mean(axis=0)
    order = np.argsort(np.arctan2(P[:, 1] - c[1], P[:, 0] - c[0]))
    Q = P[order]
    if n == 2:
        return np.array([abs(float(np.hypot(*(Q[0] - Q[1]))) - d0)])
    d = np.hypot(*(Q - np.roll(Q, -1, axis=0)).T)
    return np.abs(d - d0)


def radius_errors(P: np.ndarray, r0: float) -> np.ndarray:
    c = P.mean(axis=0)
    return np.abs(np.hypot(*(P - c).T) - r0)


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


@dataclass
class FlightRecord:
    mission: Mission
    n: int
    t_truth: list[float] = field(default_factory=list)
    truth_rows: list[np.ndarray] = field(default_factory=list)  # per t: (n, 4) east, north, up, alive
    ticks: list[tuple] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    phases: dict[int, list[list[float]]] = field(default_factory=dict)
    counters: Counter = field(default_factory=Counter)
    rejected: dict[str, int] = field(default_factory=lambda: {"decode": 0, "auth": 0, "replay": 0, "stale": 0})
    completed: bool = False
    held: bool = False  # ended with every live agent alone and holding (safety.lone = "hold")
    sim_s: float = 0.0
    wall_s: float = 0.0
    link_faults: list[dict[str, Any]] = field(default_factory=list)  # sitl.links.LinkPlan.windows()
    # per truth row, who flies in the formation: a joiner taking off, or holding outside the
    # team, is no part of it (800 m off, it once made the formation's p95 800 m)
    team_rows: list[np.ndarray] = field(default_factory=list)
    _outside: dict[int, bool] = field(default_factory=dict)
    tick_holding: list[bool] = field(default_factory=list)  # per tick row: holding outside any team

    def truth(self, now: float, agents: list) -> None:
        row = np.empty((len(agents), 4))
        for i, a in enumerate(agents):
            s = a.ap.model.state
            row[i] = (s.east, s.north, s.alt - self.mission.origin.alt, 1.0 if a.alive(now) else 0.0)
        self.t_truth.append(now)
        self.truth_rows.append(row)
        self.team_rows.append(np.array([not self._outside.get(a.sysid, True) for a in agents]))

    def tick(self, now: float, sysid: int, own, tick) -> None:
        d = tick.decision
        self._outside[sysid] = bool(d.setting.holding) or d.phase < 3
        hist = self.phases.setdefault(sysid, [])
        if not hist or hist[-1][0] != d.phase:
            hist.append([d.phase, round(now, 2)])
        for e in d.events:
            self.event(now, sysid, e)
        self.ticks.append(tick_row(now, sysid, own, tick))
        self.tick_holding.append(bool(d.setting.holding and d.setting.N == 1))

    def event(self, now: float, sysid: int, text: str) -> None:
        self.events.append({"t": round(now, 2), "sysid": sysid, "text": text})

    def count(self, what: str) -> None:
        self.counters[what] += 1

    def finish(self, now: float, completed: bool, held: bool = False) -> None:
        self.sim_s = now
        self.completed = completed
        self.held = held

    # ------------------------------------------------------------------ derived figures
    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Times (T,) and true positions (T, n, 4): east, north, up, alive."""
        return np.array(self.t_truth), np.stack(self.truth_rows) if self.truth_rows else np.zeros((0, self.n, 4))

    def transitions(self, live_s: float = 0.5) -> dict[str, float]:
        """When the team entered each phase: the first tick at which every live agent was in it.

        An agent is live while it ticks (last tick within ``live_s``): the daemons' ticks are not
        aligned in time as the simulator's are, and a lost member must not hold the team back.
        """
        out: dict[str, float] = {}
        rows = sorted(self.ticks, key=lambda r: (r[0], r[1]))
        for p in (1, 2, 3, 4):
            last: dict[int, tuple[float, int]] = {}  # sysid -> (t, phase)
            for i, row in enumerate(rows):
                t = row[0]
                last[row[1]] = (t, row[2])
                if i + 1 < len(rows) and rows[i + 1][0] == t:
                    continue  # judge after every agent's tick at this instant
                live = [ph for (tl, ph) in last.values() if t - tl <= live_s]
                if live and all(ph >= p for ph in live):
                    out[str(p)] = t
                    break
        return out

    def formation_series(self, t_from: float) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Times, neighbour pair errors and radius errors of the live team from t_from on."""
        t, P = self.positions()
        d0 = self.mission.formation.d0
        times, pairs, radii = [], [], []
        for i in np.nonzero(t >= t_from)[0]:
            alive = P[i, :, 3] > 0.5
            if len(self.team_rows) == len(t):
                alive &= self.team_rows[i]
            Q = P[i, alive, :2]
            if len(Q) < 2:
                continue
            times.append(t[i])
            pairs.append(neighbour_errors(Q, d0))
            radii.append(radius_errors(Q, self.mission.formation_radius(len(Q))))
        return np.array(times), pairs, radii

    def min_separation(self, horizontal: bool = False) -> float:
        """Least distance (m) between two live airborne aircraft: 3-D, or ``horizontal``.

        The horizontal figure is the one that matters between aircraft a few metres apart in
        altitude (altitude holds are not exact); pairs at least safety.vertical_margin apart
        vertically are left out of it, as the anti-collision leaves them.
        """
        t, P = self.positions()
        best = math.inf
        margin = self.mission.safety.vertical_margin
        for i in range(len(t)):
            alive = P[i, :, 3] > 0.5
            Q = P[i, alive, :3]
            airborne = Q[:, 2] > 5.0
            Q = Q[airborne]
            if len(Q) < 2:
                continue
            diff = Q[:, None, :] - Q[None, :, :]
            if horizontal:
                D = np.hypot(diff[..., 0], diff[..., 1])
                D[np.abs(diff[..., 2]) >= margin] = np.inf
            else:
                D = np.linalg.norm(diff, axis=2)
            D[np.diag_indices(len(Q))] = np.inf
            best = min(best, float(D.min()))
        return best

    def excursion(self) -> dict[str, float]:
        """How far any aircraft strayed from the mission area (onboard.law.guidance.mission_area).

        From the tick an agent entered Phase 1 (the take-off roll and climb are the
        autopilot's, from the field), while it is alive: the largest distance (m), and the
        turn radius at the envelope's maximum airspeed it is judged against.
        """
        t, P = self.positions()
        area = mission_area(self.mission)
        sysids = self.mission.team.sysids
        worst = 0.0
        for k, s in enumerate(sysids):
            entered = [pt for (ph, pt) in self.phases.get(s, []) if ph >= 1]
            if not entered or not len(t):
                continue
            sel = (t >= entered[0]) & (P[:, k, 3] > 0.5)
            if sel.any():
                worst = max(worst, float(area.distance(P[sel, k, :2]).max()))
        e = self.mission.envelope
        return {"max_m": worst, "turn_radius_m": turn_radius(e.airspeed_max, e.max_lateral_accel)}

    def membership(self) -> dict[str, list[list[Any]]]:
        """Each agent's agreed team over time: [t, N, members] at every change."""
        ids = self.mission.team.sysids
        out: dict[str, list[list[Any]]] = {}
        last: dict[int, tuple[int, int]] = {}
        for row in self.ticks:
            if len(row) <= _TEAM:
                continue
            key = (int(row[21]), int(row[_TEAM]))
            if last.get(row[1]) != key:
                last[row[1]] = key
                members = [s for i, s in enumerate(ids) if key[1] >= 0 and key[1] >> i & 1]
                out.setdefault(str(row[1]), []).append([row[0], key[0], members])
        return out

    def coherent_from(self, t_from: float, vl_tol: float = 1.0, blip_s: float = 1.0) -> float | None:
        """The first time from ``t_from`` after which, to the end, the team is one: every agent
        ticking in one phase, every agent that does not hold alone (a joiner outside the team, a
        lone survivor under "hold") in one agreed team, their virtual leaders within ``vl_tol``
        of each other; a disagreement shorter than ``blip_s`` (a phase change spreading by the
        peer rule, one tick) does not count. None if it never is. Without the simulator's holding record (a daemon's
        log), agents alone in their team are left out of the team check."""
        by_t: dict[float, list[tuple]] = {}
        known = len(self.tick_holding) == len(self.ticks)
        for i, row in enumerate(self.ticks):
            if row[0] >= t_from - 1e-6 and len(row) > _TEAM:
                held = self.tick_holding[i] if known else bin(int(row[_TEAM]) & 0xFFFFFFFF).count("1") <= 1
                by_t.setdefault(round(row[0], 1), []).append((row, held))
        since: float | None = None
        bad_since: float | None = None
        for t in sorted(by_t):
            rows = [r for r, _ in by_t[t]]
            flying = [r for r, held in by_t[t] if not held]
            teams = {int(r[_TEAM]) for r in flying}
            vl = np.array([(r[10], r[11]) for r in flying]) if flying else np.zeros((0, 2))
            ok = (len({r[2] for r in rows}) == 1 and len(teams) <= 1
                  and (len(vl) < 2 or float(np.ptp(vl, axis=0).max()) <= vl_tol))
            if ok:
                since = since if since is not None else t
                bad_since = None
            else:
                bad_since = bad_since if bad_since is not None else t
                if t - bad_since >= blip_s - 1e-6:
                    since = None
        return since

    def report(self) -> dict[str, Any]:
        tr = self.transitions()
        formation: dict[str, Any] = {"pair_error_m": _stats(np.zeros(0)), "radius_error_m": _stats(np.zeros(0))}
        if "4" in tr:
            _, pairs, radii = self.formation_series(tr["4"] + 30.0)
            formation = {
                "pair_error_m": _stats(np.concatenate(pairs) if pairs else np.zeros(0)),
                "radius_error_m": _stats(np.concatenate(radii) if radii else np.zeros(0)),
            }
        potential: dict[str, dict[str, float]] = {}
        for p in (1, 2, 3):
            rows = [r for r in self.ticks if r[2] == p]
            if rows:
                last = rows[-1]
                potential[str(p)] = {"final": float(last[14]), "minimum": float(last[15])}
        return {
            "n": self.n,
            "completed": bool(self.completed),
            "geometry": geometry(self.mission, self.n),
            "sim_s": round(self.sim_s, 2),
            "wall_s": round(self.wall_s, 2),
            "transitions": tr,
            "formation": formation,
            "min_separation_m": self.min_separation(),
            "min_separation_horizontal_m": _finite(self.min_separation(horizontal=True)),
            "excursion_m": self.excursion(),
            "held": bool(self.held),
            "potential": potential,
            "rejected": dict(self.rejected),
            "bus": dict(self.counters),
            "agents": [{"sysid": s, "phases": h} for s, h in sorted(self.phases.items())],
            "link_faults": self.link_faults,
            "membership": self.membership(),
            "healing": self._healing(),
            "events": self.events,
        }

    def _healing(self) -> dict[str, Any] | None:
        """After the last link fault ends: when the team is one again (``coherent_from``)."""
        if not self.link_faults:
            return None
        healed = max(float(w["end"]) for w in self.link_faults)
        t = self.coherent_from(healed)
        return {"healed_at": healed, "coherent_at": t, "healing_s": None if t is None else round(t - healed, 2)}

    def write(self, out: str | Path) -> dict[str, Any]:
        """Write report.json, truth.csv and ticks.csv into ``out``; return the report."""
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        rep = self.report()
        (d / REPORT_JSON).write_text(json.dumps(rep, indent=1, default=_json_default))
        t, P = self.positions()
        o = self.mission.origin
        sysids = self.mission.team.sysids
        with (d / TRUTH_CSV).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(TRUTH_COLUMNS)
            if len(t):
                lat, lon, alt = pymap3d.enu2geodetic(P[:, :, 0], P[:, :, 1], P[:, :, 2], o.lat, o.lon, o.alt)
                for i in range(len(t)):
                    for k, s in enumerate(sysids):
                        if P[i, k, 3] > 0.5:
                            w.writerow([f"{t[i]:.1f}", s, f"{lat[i, k]:.8f}", f"{lon[i, k]:.8f}", f"{alt[i, k]:.2f}"])
        with (d / TICKS_CSV).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(TICK_COLUMNS)
            w.writerows(self.ticks)
        return rep


_TEAM = TICK_COLUMNS.index("team")


def record_from_logs(mission: Mission, truth_csv: Path, log_dir: Path, epoch: float) -> FlightRecord:
    """A flight record from real processes: the stub's truth.csv and the daemons' logs.

    ``epoch`` is the UNIX time the stub's simulated clock started at: the daemons stamp their
    ticks and events with the autopilot's UNIX time, the truth is in simulated seconds.
    """
    sysids = mission.team.sysids
    rec = FlightRecord(mission, len(sysids))
    idx = {s: i for i, s in enumerate(sysids)}
    with truth_csv.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["sysid"]) in idx]
    if rows:
        t = np.array([float(r["t"]) for r in rows])
        k = np.array([idx[int(r["sysid"])] for r in rows])
        o = mission.origin
        e, n, u = pymap3d.geodetic2enu(np.array([float(r["lat"]) for r in rows]),
                                       np.array([float(r["lon"]) for r in rows]),
                                       np.array([float(r["alt_m"]) for r in rows]), o.lat, o.lon, o.alt)
        times, inv = np.unique(np.round(t, 2), return_inverse=True)
        P = np.zeros((len(times), len(sysids), 4))
        P[inv, k] = np.stack([e, n, u, np.ones_like(e)], axis=1)
        rec.t_truth = list(times)
        rec.truth_rows = list(P)
    ints = {"sysid", "phase", "epoch", "flags", "N", "M", "team", "heard"}
    for path in sorted(log_dir.glob("ticks-*.csv")):
        with path.open() as f:
            for r in csv.DictReader(f):
                try:
                    row = tuple(
                        round(float(r[c]) - epoch, 2) if c == "t" else int(r[c]) if c in ints else float(r[c])
                        for c in TICK_COLUMNS if c in r
                    )
                except (TypeError, ValueError):
                    continue  # a line torn by a killed process
                rec.ticks.append(row)
    rec.ticks.sort(key=lambda r: (r[0], r[1]))
    for row in rec.ticks:
        hist = rec.phases.setdefault(int(row[1]), [])
        if not hist or hist[-1][0] != row[2]:
            hist.append([row[2], row[0]])
    for path in sorted(log_dir.glob("events-*.jsonl")):
        for line in path.read_text().splitlines():
            try:
                ev = json.loads(line)
                rec.event(float(ev["t"]) - epoch, int(ev["sysid"]), str(ev["text"]))
            except (ValueError, KeyError, TypeError):
                continue
    rec.events.sort(key=lambda e: e["t"])
    rec.rejected = dict.fromkeys(REASONS, 0)
    for path in sorted(log_dir.glob("daemon-*.json")):
        summary = json.loads(path.read_text())
        for reason, count in summary.get("rejected", {}).items():
            rec.rejected[reason] = rec.rejected.get(reason, 0) + int(count)
        rec.counters["commands_sent"] += int(summary.get("commands_sent", 0))
        rec.counters["ticks"] += int(summary.get("ticks", 0))
    return rec


def geometry(mission: Mission, n: int) -> dict[str, Any]:
    """What a plot of the flight needs of the mission, in the mission's ENU frame (m)."""
    m = mission
    return {
        "origin": [m.origin.lat, m.origin.lon, m.origin.alt],
        "beacon": list(m.waiting.center.as_tuple()),
        "R0": m.waiting.R0,
        "omega0": m.waiting.omega0,
        "wp0": list(m.waiting.wp0.as_tuple()),
        "waypoints": [list(p.as_tuple()) for p in m.route.waypoints],
        "d0": m.formation.d0,
        "r0": m.formation_radius(n),
        "safety_m": m.safety.min_separation,
        "sysids": list(m.team.sysids),
    }


def _finite(x: float) -> float | None:
    """``x``, or None (JSON null) where no pair was ever close enough vertically to count."""
    return x if math.isfinite(x) else None


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(type(x))
