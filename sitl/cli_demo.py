"""``vl-sitl demo``: the whole scenario of Section III-A with real processes, in one command.

The stub vehicles (``vl-sitl vehicles``), N ``vl-onboard`` daemons and Zenoh on loopback, each
its own process; when every agent is ready the operator's `go` is sent by running
``vl-gcs go``; the mission is flown to the end of the route; then the daemons are stopped
(they leave their aircraft in LOITER), the report is built from the stub's ground truth and
the daemons' logs, and ``vl-gcs report`` draws the plots. Exit status 0 only if the mission
completed.

As soon as the swarm is up, ``zenoh.json5`` and ``swarm.key`` are in ``--out``, so an operator
can join the running swarm: ``vl-gcs --zenoh-config OUT/zenoh.json5 --key-file OUT/swarm.key watch``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import tomli_w

from onboard.mission import MissionError, load
from protocol.commander import Commander
from protocol.flags import Flag
from protocol.freshness import FreshnessConfig
from protocol.keys import write_key_file
from protocol.readiness import ready_for_go
from protocol.shared.zenoh_session import DEFAULT_BASE_PORT, ZenohSettings, loopback_config_text, open_session
from sitl.arduplane import (
    ArduPlaneError,
    Fleet,
    FleetConfig,
    TruthTap,
    default_parm,
    die_with_parent,
    ensure_isolated,
    failsafe_params,
    failsafe_parm,
    find_binary,
)
from sitl.cli_vehicles import _count, _port, _positive
from sitl.hostile import HostilePeer
from sitl.model import AIRFRAME_HELP, AIRFRAMES, DEFAULT_AIRFRAME
from sitl.report import record_from_logs
from sitl.truth import TruthRecorder

HELP = "the whole mission with real processes: stub vehicles, N vl-onboard daemons, Zenoh, vl-gcs go"

COMPLETE = Flag.COMPLETE
TAIL_S = 10.0  # simulated seconds flown after the route is complete


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-n", type=_count, default=3, help="team size (default 3)")
    p.add_argument("--speedup", type=_positive, default=None,
                   help="simulated time / wall time (default 10 on the stub, 1 on ArduPlane)")
    p.add_argument("--arduplane", default=None, metavar="PATH",
                   help="fly ArduPlane SITL instances (this binary, or a folder holding `arduplane` and "
                        "`plane.parm`) instead of the stub; runs inside a loopback-only network namespace")
    p.add_argument("--out", default="runs/demo", metavar="DIR", help="where the report goes (default runs/demo)")
    p.add_argument("--mission", default=None, metavar="FILE", help="mission file (default examples/paper.toml)")
    p.add_argument("--base-port", type=_port, default=5760, help="MAVLink TCP port of vehicle 1 (+10 per vehicle)")
    p.add_argument("--zenoh-port", type=_port, default=DEFAULT_BASE_PORT,
                   help=f"agent k's Zenoh listens on PORT+k (default {DEFAULT_BASE_PORT})")
    p.add_argument("--hostile", action="store_true",
                   help="add a hostile peer: garbage, forged and replayed messages, a forged go")
    p.add_argument("--wind", default=None, metavar="SPEED,DIR", help="passed to the vehicles")
    p.add_argument("--gps-noise", default=None, metavar="SIGMA", help="passed to the vehicles")
    p.add_argument("--airframe", choices=tuple(AIRFRAMES), default=DEFAULT_AIRFRAME,
                   help="the stub vehicles' airframe (not with --arduplane): " + AIRFRAME_HELP)
    p.add_argument("--timeout", type=_positive, default=1500.0, metavar="S",
                   help="give up after S simulated seconds (default 1500)")


def _default_mission() -> Path:
    here = Path(__file__).resolve().parents[1] / "examples" / "paper.toml"
    return here if here.is_file() else Path("examples/paper.toml")


class Demo:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out)
        self.logs = self.out / "logs"
        self.procs: dict[str, subprocess.Popen] = {}
        self.t_start = time.monotonic()
        self.fleet: Fleet | None = None
        self.speedup = args.speedup if args.speedup is not None else (1.0 if args.arduplane else 10.0)

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = (self.logs / f"{name}.log").open("w")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"), preexec_fn=die_with_parent)
        self.procs[name] = p
        return p

    def _stop(self, names: list[str], timeout: float = 10.0) -> None:
        for n in names:
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for n in names:
            p = self.procs.get(n)
            if p is None:
                continue
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def stop_all(self) -> None:
        daemons = [n for n in self.procs if n.startswith("onboard-")]
        self._stop(daemons)
        self._stop(["vehicles"])
        self._stop(list(self.procs))
        if self.fleet is not None:
            self.fleet.stop()

    def _check_children(self) -> None:
        if self.fleet is not None:
            self.fleet.check()
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = (self.logs / f"{name}.log").read_text()[-1500:]
                raise RuntimeError(f"{name} exited with status {p.returncode}:\n{tail}")

    # ------------------------------------------------------------------ the run
    def run(self) -> int:
        a = self.args
        mission_path = Path(a.mission) if a.mission else _default_mission()
        try:
            mission = load(mission_path)
        except MissionError as e:
            print(f"vl-sitl demo: {e}", file=sys.stderr)
            return 2
        n = a.n
        if self.out.exists():
            shutil.rmtree(self.out)
        self.logs.mkdir(parents=True)
        # The team of n: the mission file the daemons read, with sysids 1..n.
        doc = tomllib.loads(mission_path.read_text())
        doc.setdefault("team", {})["sysids"] = list(range(1, n + 1))
        mfile = self.out / "mission.toml"
        mfile.write_text(tomli_w.dumps(doc))
        mission = load(mfile)
        swarm = mission.team.name
        key_file = self.out / "swarm.key"
        key = write_key_file(key_file)
        endpoints = {k: f"tcp/127.0.0.1:{a.zenoh_port + k}" for k in range(1, n + 1)}
        for k, ep in endpoints.items():
            others = [e for j, e in endpoints.items() if j != k]
            (self.logs / f"zenoh-{k}.json5").write_text(loopback_config_text([ep], others))
        zfile = self.out / "zenoh.json5"
        zfile.write_text(loopback_config_text([], list(endpoints.values())))

        epoch = float(int(time.time()))
        w = mission.waiting.wp0
        # On the field 250 m south of WP0, 40 m apart, as the lockstep simulator places them.
        home = mission.origin.to_geodetic(w.east - 40.0 * (n - 1) / 2, w.north - 250.0, 0.0)
        py = sys.executable
        truth_tap = None
        if a.arduplane:
            truth_tap = self._start_arduplane(mission, n, int(epoch))
        else:
            veh = [py, "-m", "sitl.cli", "vehicles", "-n", str(n), "--speedup", str(self.speedup),
                   "--base-port", str(a.base_port), "--home",
                   f"{home[0]:.7f},{home[1]:.7f},{mission.origin.alt}",
                   "--spacing", "40", "--unix-epoch", str(epoch), "--truth", str(self.out / "truth.csv")]
            # The GCS failsafe, as on any aircraft vl-onboard flies (it refuses to fly without).
            veh += [a for k, v in failsafe_params(self.speedup).items() for a in ("--param", f"{k}={v:g}")]
            if a.wind:
                veh += ["--wind", a.wind]
            if a.gps_noise:
                veh += ["--gps-noise", a.gps_noise]
            veh += ["--airframe", a.airframe]
            self._spawn("vehicles", veh)
        for k in range(1, n + 1):
            self._spawn(f"onboard-{k}", [
                py, "-m", "onboard.adapters.cli", "--mission", str(mfile), "--sysid", str(k),
                "--mavlink", f"tcp:127.0.0.1:{a.base_port + 10 * (k - 1)}", "--key-file", str(key_file),
                "--zenoh-config", str(self.logs / f"zenoh-{k}.json5"), "--log-dir", str(self.logs),
                "--connect-timeout", "30",
            ])
        ports = ", ".join(f"{k}: tcp:127.0.0.1:{a.base_port + 10 * (k - 1)}" for k in range(1, n + 1))
        kind = "ArduPlane SITL instances" if a.arduplane else "vehicles"
        print(f"vl-sitl demo: {n} {kind} at {self.speedup:g}x, MAVLink {ports}")
        print(f"  MAVProxy: mavproxy.py --master tcp:127.0.0.1:{a.base_port}  (QGroundControl: a TCP link there)")
        print(f"  operator: vl-gcs --zenoh-config {zfile} --key-file {key_file} --swarm {swarm} watch", flush=True)

        gcs = [py, "-m", "gcs.cli", "--zenoh-config", str(zfile), "--key-file", str(key_file), "--swarm", swarm]
        with open_session(ZenohSettings(config_file=str(zfile))) as session:
            # Only to follow progress: the operator's decisions go through `vl-gcs`, a process.
            watch = Commander(session, swarm, key, sender=254, clock=lambda: self._swarm_time(watch, epoch),
                              freshness=FreshnessConfig(stale_ms=10**9, future_ms=10**9))
            with watch, (HostilePeer(session, swarm, list(range(1, n + 1))) if a.hostile
                         else contextlib.nullcontext()) as hostile:
                try:
                    completed, done_t = self._fly(watch, gcs, n, epoch)
                finally:
                    if truth_tap is not None:
                        truth_tap.stop()
                sent = dict(hostile.sent) if hostile is not None else {}
        self.stop_all()
        if truth_tap is not None:
            truth_tap.recorder.write_csv(self.out / "truth.csv")
        return self._report(mission, epoch, completed, done_t, gcs, sent)

    def _start_arduplane(self, mission, n: int, epoch: int) -> TruthTap:
        """n ArduPlane SITL instances on the field 250 m south of WP0, 40 m apart, facing north;
        their truth read on SERIAL1."""
        binary = find_binary(self.args.arduplane)
        w = mission.waiting.wp0
        homes = []
        for i in range(n):
            lat, lon, _ = mission.origin.to_geodetic(w.east - 40.0 * (n - 1) / 2 + 40.0 * i, w.north - 250.0, 0.0)
            homes.append((lat, lon, mission.origin.alt))
        parm = default_parm(binary)
        # plane.parm, then the GCS failsafe vl-onboard requires (ArduPlane's defaults leave it off).
        defaults = ((parm,) if parm else ()) + (failsafe_parm(self.out / "arduplane", self.speedup),)
        self.fleet = Fleet(FleetConfig(binary, tuple(homes), self.out / "arduplane", speedup=self.speedup,
                                       start_time=epoch, defaults=defaults))
        self.fleet.start()
        return TruthTap(n, self.fleet, TruthRecorder()).start()

    @staticmethod
    def _swarm_time(watch: Commander, epoch: float) -> float:
        ts = [s.time_ms * 1e-3 for s in watch.states().values()]
        return max(ts) if ts else epoch

    def _fly(self, watch: Commander, gcs: list[str], n: int, epoch: float) -> tuple[bool, float | None]:
        a = self.args
        go_sent = False
        done_t: float | None = None
        last_print = 0.0
        go_tries = 0
        while True:
            self._check_children()
            states = watch.states()
            t = self._swarm_time(watch, epoch) - epoch
            if time.monotonic() - last_print >= 2.0:
                last_print = time.monotonic()
                cells = []
                for k in range(1, n + 1):
                    s = states.get(k)
                    cells.append(f"{k}: -" if s is None else
                                 f"{k}: P{s.phase}{' ready' if ready_for_go(s.phase, s.flags) else ''}")
                print(f"  [{t:6.0f} s simulated, {time.monotonic() - self.t_start:5.0f} s wall]  " + "  ".join(cells),
                      flush=True)
            if len(states) == n and not go_sent and all(ready_for_go(s.phase, s.flags) for s in states.values()):
                go_tries += 1
                print("  every agent ready: vl-gcs go", flush=True)
                r = subprocess.run([*gcs, "go", "--timeout", "10"], capture_output=True, text=True, timeout=60)
                for line in (r.stdout + r.stderr).strip().splitlines():
                    print(f"    {line}")
                if r.returncode == 0:
                    go_sent = True
                elif go_tries >= 5:
                    raise RuntimeError("vl-gcs go failed 5 times")
            if states and all(s.flags & COMPLETE for s in states.values()) and len(states) == n:
                done_t = done_t if done_t is not None else t
                if t - done_t >= TAIL_S:
                    return True, done_t
            if t > a.timeout:
                return False, None
            time.sleep(0.1)

    def _report(self, mission, epoch: float, completed: bool, done_t: float | None, gcs: list[str],
                sent: dict[str, int]) -> int:
        rec = record_from_logs(mission, self.out / "truth.csv", self.logs, epoch)
        if done_t is not None:
            # The report is of the mission: after it, the daemons handed their aircraft to LOITER.
            end = done_t + TAIL_S
            keep = [i for i, t in enumerate(rec.t_truth) if t <= end]
            rec.t_truth = [rec.t_truth[i] for i in keep]
            rec.truth_rows = [rec.truth_rows[i] for i in keep]
        rec.finish(rec.t_truth[-1] if rec.t_truth else 0.0, completed)
        rec.wall_s = time.monotonic() - self.t_start
        if sent:
            rec.counters.update({f"hostile_{k}": v for k, v in sent.items()})
        rep = rec.write(self.out)
        r = subprocess.run([*gcs[:1], "-m", "gcs.report", str(self.out)], capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            print(f"vl-sitl demo: plots failed: {r.stderr.strip()}", file=sys.stderr)
        f = rep["formation"]["pair_error_m"]
        print(f"{'completed' if completed else 'NOT completed'}: {rep['sim_s']:.0f} s simulated in "
              f"{rep['wall_s']:.0f} s; phases entered at {rep['transitions']}; phase-4 pair error p95 {f['p95']:.2f} m;"
              f" min separation {rep['min_separation_m']:.1f} m; rejected {rep['rejected']} -> {self.out}")
        (self.out / "demo.json").write_text(json.dumps({"hostile_sent": sent, "epoch": epoch}, indent=1))
        return 0 if completed else 1


def main(args: argparse.Namespace) -> int:
    if args.arduplane and args.airframe != DEFAULT_AIRFRAME:
        print(f"vl-sitl demo: --airframe {args.airframe} is the stub's: ArduPlane SITL flies its own", file=sys.stderr)
        return 2
    if args.arduplane:
        try:
            find_binary(args.arduplane)
            ensure_isolated([sys.executable, "-m", "sitl.cli", "demo", *sys.argv[2:]])
        except ArduPlaneError as e:
            print(f"vl-sitl demo: {e}", file=sys.stderr)
            return 2
    demo = Demo(args)
    try:
        return demo.run()
    except KeyboardInterrupt:
        print("\nvl-sitl demo: interrupted; stopping every process", file=sys.stderr)
        return 130
    except (RuntimeError, OSError, subprocess.TimeoutExpired, ArduPlaneError) as e:
        print(f"vl-sitl demo: {e}", file=sys.stderr)
        return 1
    finally:
        demo.stop_all()

