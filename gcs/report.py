"""``vl-gcs report DIR``: the flight report of a run directory (formats in docs/design.md).

Reads ``report.json``, ``truth.csv`` and ``ticks.csv`` as written by ``vl-sitl sim`` or
``vl-sitl demo``, writes the paper's Fig. 6-8 (``trajectories.png``, ``distance_to_vl.png``,
``potential.png``) and ``summary.txt`` beside them. The demo merges ticks from several daemons'
logs, so rows may come unsorted, with gaps, or with empty fields: all of that is tolerated; a
file that cannot be read as the format says raises :class:`ReportError`, which the CLI turns
into one line on stderr and exit status 2.

Only stdlib, numpy, pymap3d, matplotlib and the run directory's schema (protocol/report_schema.py)
here: nothing imports ``onboard`` or ``sitl``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from protocol.errors import VlswarmError
from protocol.report_schema import REPORT_JSON, TICKS_CSV, TRUTH_COLUMNS, TRUTH_CSV

HELP = "write the flight report (Fig. 6-8 plots and a summary) of a run directory"

SUMMARY_TXT = "summary.txt"
TRAJECTORIES_PNG = "trajectories.png"
DISTANCE_PNG = "distance_to_vl.png"
POTENTIAL_PNG = "potential.png"
OUTPUTS = (TRAJECTORIES_PNG, DISTANCE_PNG, POTENTIAL_PNG, SUMMARY_TXT)

# The columns the report reads, found by name: a producer writes them all
# (protocol.report_schema.TICK_COLUMNS), in any order.
TICK_COLUMNS_USED = ("t", "sysid", "phase", "vl_x", "vl_y", "r0", "potential", "potential_min")

PHASE_NAMES = {0: "take-off", 1: "wait", 2: "transition", 3: "formation", 4: "mission"}


class ReportError(VlswarmError):
    """A run directory that cannot be reported on; the message names the file and the problem."""


@dataclass
class RunData:
    """One run, in the local ENU frame (m) about ``geometry["origin"]``; times in seconds since start."""

    run_dir: Path
    report: dict[str, Any]
    geometry: dict[str, Any]
    # sysid -> (T, 4) array of t, east, north, up; sorted by t.
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    # column name -> array over all tick rows, sorted by (sysid, t).
    ticks: dict[str, np.ndarray] = field(default_factory=dict)
    transitions: dict[int, float] = field(default_factory=dict)
    # sysid -> [(phase, t entered), ...]
    agent_phases: dict[int, list[tuple[int, float]]] = field(default_factory=dict)

    @property
    def sysids(self) -> list[int]:
        """Every sysid that appears anywhere in the run."""
        ids = set(self.geometry.get("sysids") or []) | set(self.truth) | set(self.agent_phases)
        if self.ticks and len(self.ticks["sysid"]):
            ids |= {int(s) for s in np.unique(self.ticks["sysid"])}
        return sorted(ids)

    def ticks_of(self, sysid: int) -> dict[str, np.ndarray]:
        """The tick columns of one agent, sorted by t."""
        if not self.ticks:
            return {c: np.zeros(0) for c in TICK_COLUMNS_USED}
        sel = self.ticks["sysid"] == sysid
        return {c: v[sel] for c, v in self.ticks.items()}


# ---------------------------------------------------------------------------------- reading
def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise ReportError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ReportError(f"{path}: cannot read: {e}") from None


def _read_json(path: Path) -> dict[str, Any]:
    text = _read_text(path)
    try:
        rep = json.loads(text)
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    if not isinstance(rep, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(rep).__name__}")
    return rep


def _read_csv(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns of a numeric CSV by header name; empty fields become NaN.

    Rows of the wrong width are dropped: a daemon killed mid-write leaves a short last line, and
    losing that one row is better than refusing the whole log.
    """
    text = _read_text(path)
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise ReportError(f"{path}: empty, expected a header line {','.join(required)}")
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    missing = [c for c in required if c not in header]
    if missing:
        raise ReportError(f"{path}: header lacks column(s) {','.join(missing)}")
    width = len(header)
    body = [(i, ln) for i, ln in enumerate(lines[1:], start=2) if ln.strip() and ln.count(",") == width - 1]
    if not body:
        arr = np.zeros((0, width))
    else:
        try:
            # The C parser is ~20x faster than a Python loop; the loop below only runs for files
            # with empty fields or garbage, and then names the offending line.
            arr = np.loadtxt([ln for _, ln in body], delimiter=",", ndmin=2, dtype=float)
        except ValueError:
            arr = np.empty((len(body), width))
            for k, (lineno, ln) in enumerate(body):
                for j, cell in enumerate(ln.split(",")):
                    cell = cell.strip()
                    try:
                        arr[k, j] = float(cell) if cell else math.nan
                    except ValueError:
                        raise ReportError(
                            f"{path}: line {lineno}: column {header[j]} is {cell!r}, not a number"
                        ) from None
    return {name: arr[:, header.index(name)] for name in required}


def _number(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ReportError(f"report.json: {where} should be a number, got {x!r}")
    return float(x)


def _point(x: Any, where: str) -> list[float]:
    if not isinstance(x, list | tuple) or len(x) < 2:
        raise ReportError(f"report.json: {where} should be [east, north], got {x!r}")
    return [_number(v, where) for v in x[:2]]


def _geometry(rep: dict[str, Any]) -> dict[str, Any]:
    g = rep.get("geometry")
    if not isinstance(g, dict):
        raise ReportError("report.json: no geometry section (origin, beacon, waypoints ...)")
    origin = g.get("origin")
    if not isinstance(origin, list | tuple) or len(origin) != 3:
        raise ReportError(f"report.json: geometry.origin should be [lat, lon, alt], got {origin!r}")
    out: dict[str, Any] = {"origin": [_number(v, "geometry.origin") for v in origin]}
    for key in ("beacon", "wp0"):
        out[key] = _point(g[key], f"geometry.{key}") if g.get(key) is not None else None
    wps = g.get("waypoints") or []
    if not isinstance(wps, list):
        raise ReportError(f"report.json: geometry.waypoints should be a list, got {wps!r}")
    out["waypoints"] = [_point(p, "geometry.waypoints[]") for p in wps]
    for key in ("R0", "omega0", "d0", "r0", "safety_m"):
        out[key] = _number(g[key], f"geometry.{key}") if g.get(key) is not None else None
    sysids = g.get("sysids") or []
    if not isinstance(sysids, list) or not all(isinstance(s, int) for s in sysids):
        raise ReportError(f"report.json: geometry.sysids should be a list of integers, got {sysids!r}")
    out["sysids"] = list(sysids)
    return out


def _transitions(rep: dict[str, Any]) -> dict[int, float]:
    tr = rep.get("transitions") or {}
    if not isinstance(tr, dict):
        raise ReportError(f"report.json: transitions should be an object, got {tr!r}")
    try:
        return {int(p): _number(t, f"transitions.{p}") for p, t in tr.items()}
    except ValueError:
        raise ReportError(f"report.json: transitions keys should be phase numbers, got {list(tr)}") from None


def _agent_phases(rep: dict[str, Any]) -> dict[int, list[tuple[int, float]]]:
    agents = rep.get("agents") or []
    if not isinstance(agents, list):
        raise ReportError(f"report.json: agents should be a list, got {agents!r}")
    out: dict[int, list[tuple[int, float]]] = {}
    for a in agents:
        if not isinstance(a, dict) or not isinstance(a.get("sysid"), int):
            raise ReportError(f"report.json: agents[] entries need an integer sysid, got {a!r}")
        hist = a.get("phases") or []
        if not isinstance(hist, list) or not all(isinstance(h, list | tuple) and len(h) == 2 for h in hist):
            raise ReportError(f"report.json: agents[sysid {a['sysid']}].phases should be [[phase, t], ...]")
        out[a["sysid"]] = [(int(_number(p, "agents[].phases")), _number(t, "agents[].phases")) for p, t in hist]
    return out


def load_run(run_dir: Path) -> RunData:
    """Read a run directory; raise :class:`ReportError` naming the file if something is wrong."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such directory")
    rep = _read_json(run_dir / REPORT_JSON)
    geo = _geometry(rep)
    data = RunData(run_dir=run_dir, report=rep, geometry=geo, transitions=_transitions(rep),
                   agent_phases=_agent_phases(rep))

    tr = _read_csv(run_dir / TRUTH_CSV, TRUTH_COLUMNS)
    ok = np.isfinite(tr["t"]) & np.isfinite(tr["sysid"]) & np.isfinite(tr["lat"]) & np.isfinite(tr["lon"])
    tr = {k: v[ok] for k, v in tr.items()}
    lat0, lon0, alt0 = geo["origin"]
    # Same frame as the ticks' x, y, z: ENU about the mission origin.
    e, n, u = pymap3d.geodetic2enu(tr["lat"], tr["lon"], np.nan_to_num(tr["alt_m"], nan=alt0), lat0, lon0, alt0)
    e, n, u = np.atleast_1d(e), np.atleast_1d(n), np.atleast_1d(u)
    sid = tr["sysid"].astype(int)
    for s in np.unique(sid):
        sel = sid == s
        order = np.argsort(tr["t"][sel], kind="stable")
        data.truth[int(s)] = np.column_stack([tr["t"][sel], e[sel], n[sel], u[sel]])[order]

    tk = _read_csv(run_dir / TICKS_CSV, TICK_COLUMNS_USED)
    ok = np.isfinite(tk["t"]) & np.isfinite(tk["sysid"])
    order = np.lexsort((tk["t"][ok], tk["sysid"][ok]))
    data.ticks = {k: v[ok][order] for k, v in tk.items()}
    data.ticks["sysid"] = data.ticks["sysid"].astype(int)
    return data


# ---------------------------------------------------------------------------------- summary
def _m(x: Any) -> str:
    return f"{x:.2f} m" if isinstance(x, int | float) and math.isfinite(x) else "n/a"


def _stats_line(st: Any) -> str:
    st = st if isinstance(st, dict) else {}
    return f"median {_m(st.get('median'))}, p95 {_m(st.get('p95'))}, max {_m(st.get('max'))}"


def _section(rep: dict[str, Any], key: str) -> dict[str, Any]:
    """A section of report.json that should be an object; empty if it is missing or is not."""
    v = rep.get(key)
    return v if isinstance(v, dict) else {}


def summary_text(data: RunData) -> str:
    """A short human summary of report.json."""
    rep, geo = data.report, data.geometry
    lines = [f"Flight report of {data.run_dir} (n={rep.get('n', len(data.sysids))})"]
    sim_s, wall_s = rep.get("sim_s"), rep.get("wall_s")
    timing = ""
    if isinstance(sim_s, int | float):
        timing = f": {sim_s:.1f} s simulated" + (f" in {wall_s:.1f} s wall" if isinstance(wall_s, int | float) else "")
    lines.append(("mission COMPLETED" if rep.get("completed") else "mission NOT completed") + timing)

    entered = []
    for p in (1, 2, 3, 4):
        t = data.transitions.get(p)
        entered.append(f"{p} {PHASE_NAMES[p]} " + (f"at {t:.1f} s" if t is not None else "not reached"))
    lines.append("team entered phase " + "; ".join(entered))
    for s, hist in sorted(data.agent_phases.items()):
        lines.append(f"  sysid {s}: " + ", ".join(f"{p}@{t:.1f}" for p, t in hist))

    f = _section(rep, "formation")
    lines.append(f"phase-4 pair error |d_ij - d0|: {_stats_line(f.get('pair_error_m'))}")
    lines.append(f"phase-4 radius error |r - r0|: {_stats_line(f.get('radius_error_m'))}")

    sep, safety = rep.get("min_separation_m"), geo.get("safety_m")
    if not isinstance(sep, int | float) or not math.isfinite(sep):
        lines.append("min separation: n/a (never two airborne at once)")
    elif safety is None:
        lines.append(f"min separation {sep:.1f} m (no safety distance in geometry)")
    else:
        verdict = "PASS" if sep >= safety else "FAIL"
        lines.append(f"min separation {sep:.1f} m vs safety {safety:.1f} m: {verdict}")

    pot = _section(rep, "potential")
    parts = []
    for ph, v in sorted(pot.items()):
        if isinstance(v, dict) and all(isinstance(v.get(k), int | float) for k in ("final", "minimum")):
            parts.append(f"phase {ph} {v['final']:.4f} vs U* {v['minimum']:.4f} (gap {v['final'] - v['minimum']:.4f})")
    lines.append("potential final vs minimum: " + ("; ".join(parts) if parts else "n/a"))

    rej = _section(rep, "rejected")
    counts = {k: v for k, v in rej.items() if isinstance(v, int)}
    lines.append(f"rejected messages: {sum(counts.values())}"
                 + (" (" + ", ".join(f"{k} {v}" for k, v in counts.items()) + ")" if counts else ""))
    events = rep.get("events")
    lines.append(f"events: {len(events) if isinstance(events, list) else 0}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------- entry points
def make_report(run_dir: Path) -> str:
    """Write the Fig. 6-8 plots and summary.txt into ``run_dir``; return the summary text."""
    from gcs import plots  # matplotlib costs ~0.5 s to import: only pay it when plotting

    data = load_run(Path(run_dir))
    text = summary_text(data)
    figures = {
        TRAJECTORIES_PNG: plots.trajectories_figure(data),
        DISTANCE_PNG: plots.distance_figure(data),
        POTENTIAL_PNG: plots.potential_figure(data),
    }
    for name, fig in figures.items():
        path = data.run_dir / name
        try:
            fig.savefig(path, format="png")
        except OSError as e:
            raise ReportError(f"{path}: cannot write: {e.strerror or e}") from None
    path = data.run_dir / SUMMARY_TXT
    try:
        path.write_text(text)
    except OSError as e:
        raise ReportError(f"{path}: cannot write: {e.strerror or e}") from None
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``vl-gcs report``."""
    parser.add_argument("dir", type=Path, metavar="DIR",
                        help="run directory holding report.json, truth.csv and ticks.csv (vl-sitl sim/demo --out)")


def main(args: argparse.Namespace) -> int:
    """Print the summary and the files written; 0 on success, 2 (one line on stderr) on bad input."""
    run_dir = Path(args.dir)
    try:
        text = make_report(run_dir)
    except ReportError as e:
        print(f"vl-gcs report: {e}", file=sys.stderr)
        return 2
    print(text, end="")
    for name in OUTPUTS:
        print(f"wrote {run_dir / name}")
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="python -m gcs.report", description=HELP)
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
