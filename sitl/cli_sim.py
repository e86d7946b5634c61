"""``vl-sitl sim``: the lockstep simulator, in-process, faster than real time, same report as the demo."""

from __future__ import annotations

import argparse
import sys
import time

from onboard.mission import MissionError, load
from sitl.cli_vehicles import _count, _nonneg, _wind, _wrap
from sitl.faults import parse_at
from sitl.links import LinkPlan, parse_cut, parse_outage, parse_partition, plan_sysids
from sitl.model import AIRFRAME_HELP, AIRFRAMES, DEFAULT_AIRFRAME
from sitl.sim import SimConfig, Simulation, team_mission

HELP = "fly a mission file in lockstep (vehicles + the daemon's core + an in-memory peer bus)"


def _probability(text: str) -> float:
    v = float(text)
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1), got {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", required=True, metavar="FILE", help="mission file (TOML)")
    p.add_argument("-n", type=_wrap(_count), default=None, metavar="N",
                   help="team size (default: the mission's team; otherwise sysids 1..N)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latency", type=_wrap(_nonneg), default=0.0, metavar="MS", help="peer bus latency")
    p.add_argument("--jitter", type=_wrap(_nonneg), default=0.0, metavar="MS", help="extra random delay")
    p.add_argument("--loss", type=_wrap(_probability), default=0.0, metavar="P", help="peer bus loss")
    p.add_argument("--gps-noise", type=_wrap(_nonneg), default=0.0, metavar="SIGMA", help="GPS noise, m")
    p.add_argument("--wind", type=_wrap(_wind), default=(0.0, 0.0), metavar="SPEED,DIR")
    p.add_argument("--kill", type=_wrap(parse_at), action="append", default=[], metavar="SYSID@T")
    p.add_argument("--join", type=_wrap(parse_at), action="append", default=[], metavar="SYSID@T",
                   help="the vehicle boots at T instead of 0")
    p.add_argument("--partition", type=_wrap(parse_partition), action="append", default=[],
                   metavar="A,B|C@T1-T2", help="the groups do not hear each other from T1 to T2")
    p.add_argument("--cut", type=_wrap(parse_cut), action="append", default=[], metavar="SRC>DST@T1-T2",
                   help="SRC's messages do not reach DST from T1 to T2")
    p.add_argument("--outage", type=_wrap(parse_outage), action="append", default=[], metavar="T1-T2",
                   help="no agent hears any other from T1 to T2")
    p.add_argument("--no-auto-go", action="store_true", help="do not give the operator's go")
    p.add_argument("--airframe", choices=tuple(AIRFRAMES), default=DEFAULT_AIRFRAME, help=AIRFRAME_HELP)
    p.add_argument("--max-time", type=_wrap(_nonneg), default=1500.0, metavar="S", help="simulated limit")
    p.add_argument("--out", required=True, metavar="DIR", help="where report.json and truth.csv go")


def main(args: argparse.Namespace) -> int:
    try:
        mission = load(args.mission)
    except MissionError as e:
        print(f"vl-sitl sim: {e}", file=sys.stderr)
        return 2
    n = args.n or mission.team.n
    if n != mission.team.n:  # the checks on the team's size (M | N, the layers), for the team that flies
        try:
            mission = load(args.mission, sysids=range(1, n + 1))
        except MissionError as e:
            print(f"vl-sitl sim: {e} (for -n {n}: sysids 1..{n})", file=sys.stderr)
            return 2
    sysids = team_mission(mission, n).team.sysids
    for flag, items in (("--kill", args.kill), ("--join", args.join)):
        for sysid, _ in items:
            if sysid not in sysids:
                print(f"vl-sitl sim: {flag} {sysid}@..: sysid {sysid} is not in the team {list(sysids)}",
                      file=sys.stderr)
                return 2
    links = LinkPlan(tuple(args.partition), tuple(args.cut), tuple(args.outage))
    bad = sorted(plan_sysids(links) - set(sysids))
    if bad:
        print(f"vl-sitl sim: link faults name sysid {bad[0]}, not in the team {list(sysids)}", file=sys.stderr)
        return 2
    cfg = SimConfig(
        n=n, seed=args.seed, latency_ms=args.latency, jitter_ms=args.jitter, loss=args.loss,
        gps_noise=args.gps_noise, wind=args.wind, kills=tuple(args.kill), joins=tuple(args.join),
        auto_go=not args.no_auto_go, max_time=args.max_time, airframe=args.airframe, links=links,
    )
    t0 = time.perf_counter()
    sim = Simulation(mission, cfg)
    rec = sim.run()
    rec.wall_s = time.perf_counter() - t0
    rep = rec.write(args.out)
    f = rep["formation"]["pair_error_m"]
    hsep = rep["min_separation_horizontal_m"]
    ended = "completed" if rep["completed"] else "held (a lone survivor circles)" if rep["held"] else "NOT completed"
    print(
        f"{ended}: {rep['sim_s']:.0f} s simulated in "
        f"{rep['wall_s']:.1f} s; phases entered at {rep['transitions']}; phase-4 pair error "
        f"p95 {f['p95']:.2f} m; min separation {rep['min_separation_m']:.1f} m (horizontal, within "
        f"{mission.safety.vertical_margin:g} m of altitude: {'none' if hsep is None else f'{hsep:.1f} m'}); "
        f"max excursion {rep['excursion_m']['max_m']:.1f} m -> {args.out}"
    )
    if rep["healing"]:
        h = rep["healing"]
        print(f"link faults {', '.join(w['spec'] for w in rep['link_faults'])}: one team again "
              + ("never" if h["healing_s"] is None else f"{h['healing_s']:.1f} s after {h['healed_at']:g} s"))
    return 0 if rep["completed"] or rep["held"] else 1


