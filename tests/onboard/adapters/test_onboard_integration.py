"""The whole mission with real processes: 3 stub vehicles, 3 `vl-onboard` daemons, Zenoh on loopback.

The stub vehicles speak MAVLink 2 over TCP, run 10 times faster than real time, and record the
ground truth; each daemon is its own process with its own Zenoh config file (explicit loopback
endpoints, multicast scouting off); the operator's `go` goes through the real peer layer.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from support import PAPER, ROOT, vl_onboard, wait_until

from onboard.mission import load
from protocol.ardupilot import MavCmd, PlaneMode
from protocol.commander import Commander, CommandResult
from protocol.flags import Flag
from protocol.freshness import FreshnessConfig
from protocol.keys import write_key_file
from protocol.messages import AckResult, CommandCode
from protocol.shared.zenoh_session import ZenohSettings, loopback_config_text, open_session
from sitl.arduplane import failsafe_params
from sitl.mavlink_server import Swarm, start_in_thread
from sitl.ports import free_ports
from sitl.truth import TruthRecorder

pytestmark = pytest.mark.integration

MISSION = PAPER
SPEEDUP = 10.0
N = 3


class Team:
    def __init__(self, tmp: Path, speedup: float = SPEEDUP) -> None:
        self.tmp = tmp
        self.speedup = speedup
        self.mission = load(MISSION)
        base = free_ports(N, step=10)[0]
        self.truth = TruthRecorder()
        self.swarm = Swarm(N, base_port=base, speedup=speedup, truth=self.truth, params=failsafe_params(speedup))
        self.thread = start_in_thread(self.swarm)
        self.key_file = tmp / "swarm.key"
        write_key_file(self.key_file)
        zports = free_ports(N)
        self.endpoints = [f"tcp/127.0.0.1:{p}" for p in zports]
        self.base = base
        self.procs: dict[int, subprocess.Popen] = {}
        for sysid in range(1, N + 1):
            self.start(sysid)
        gcs = tmp / "gcs.json5"
        gcs.write_text(loopback_config_text([], self.endpoints))
        self.session = open_session(ZenohSettings(config_file=str(gcs)))
        # The swarm's clock runs 10x: stamp commands in it, from the newest state heard.
        self.cmd = Commander(self.session, self.mission.team.name, bytes.fromhex(self.key_file.read_text().strip()),
                             clock=self._swarm_time,
                             freshness=FreshnessConfig(stale_ms=10**9, future_ms=10**9))
        self.cmd.__enter__()

    def start(self, sysid: int, run: int = 0) -> None:
        """vl-onboard for ``sysid``, as an operator starts it (again: ``run`` > 0, logs of its own)."""
        i = sysid - 1
        conf = self.tmp / f"zenoh-{sysid}.json5"
        others = [e for e in self.endpoints if e != self.endpoints[i]]
        conf.write_text(loopback_config_text([self.endpoints[i]], others))
        logs = self.tmp / ("logs" if run == 0 else f"logs-run{run}")
        out = self.tmp / (f"d{sysid}.out" if run == 0 else f"d{sysid}-run{run}.out")
        self.procs[sysid] = subprocess.Popen(
            vl_onboard(MISSION, self.base + 10 * i, sysid, self.key_file, conf, logs),
            stdout=out.open("w"), stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=ROOT,
        )

    def _swarm_time(self) -> float:
        ts = [s.time_ms * 1e-3 for s in self.cmd.states().values()]
        return max(ts) if ts else time.time()

    def alive(self) -> None:
        for sysid, p in self.procs.items():
            if p.poll() is not None:
                pytest.fail(f"vl-onboard {sysid} exited with {p.returncode}:\n" +
                            (self.tmp / f"d{sysid}.out").read_text()[-3000:])

    def phases(self) -> dict[int, int]:
        return {k: s.phase for k, s in self.cmd.states().items()}

    def go_when_ready(self) -> CommandResult:
        """Wait for every agent ready in phase 1, then the operator's go to all of them."""
        wait_until(lambda: len(self.phases()) == N and all(
            s.phase == 1 and s.flags & Flag.READY for s in self.cmd.states().values()),
            timeout=600 / self.speedup + 60, what="every agent ready in phase 1", check=self.alive)
        return self.cmd.send(CommandCode.GO, range(1, N + 1), timeout=10.0)

    def __enter__(self) -> Team:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.cmd.__exit__(None, None, None)
        self.session.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        self.thread.stop()


@pytest.fixture
def team(tmp_path: Path) -> Iterator[Team]:
    with Team(tmp_path) as t:
        yield t


@pytest.mark.exclusive
def test_three_daemons_fly_the_mission_to_phase_4(team: Team) -> None:
    m = team.mission
    res = team.go_when_ready()
    assert not res.missing and all(a.result == AckResult.ACCEPTED for a in res.acks.values())
    wait_until(lambda: all(p == 4 for p in team.phases().values()) and len(team.phases()) == N,
               timeout=900 / SPEEDUP + 60, what="every agent in phase 4", check=team.alive)
    t4 = team.swarm.now
    # Fly 60 s of the route, then stop every daemon as an operator would.
    wait_until(lambda: team.swarm.now >= t4 + 60.0, timeout=60 / SPEEDUP + 30, what="60 s of phase 4",
               check=team.alive)
    for p in team.procs.values():
        p.send_signal(signal.SIGTERM)
    for sysid, p in team.procs.items():
        assert p.wait(timeout=20) == 0, (team.tmp / f"d{sysid}.out").read_text()[-2000:]
    # SIGTERM leaves each aircraft in LOITER, not on a heading hold that flies away.
    assert [ap.mode for ap in team.swarm.autopilots] == [12] * N

    logs = team.tmp / "logs"
    for sysid in range(1, N + 1):
        summary = json.loads((logs / f"daemon-{sysid}.json").read_text())
        order = [p for p, _ in summary["phases"]]
        assert order == [0, 1, 2, 3, 4], f"sysid {sysid} phases {summary['phases']}"
        assert summary["ticks"] > 500
        # Arming may be refused until the pre-arm checks pass; a GUIDED setpoint never should be.
        assert set(summary["command_nacks"]) <= {str(MavCmd.COMPONENT_ARM_DISARM.value)}, summary["command_nacks"]
        # Nothing malformed, forged or replayed between honest daemons. States judged too old or
        # early by 1 s of simulated time (100 ms of wall time at 10x on a loaded machine) may be.
        rej = summary["rejected"]
        assert rej["decode"] == rej["auth"] == rej["replay"] == rej["foreign"] == 0, rej
        with (logs / f"ticks-{sysid}.csv").open() as f:
            rows = list(csv.DictReader(f))
        # The loop ran at 10 Hz of the autopilot's clock, not of the wall clock.
        t = np.array([float(r["t"]) for r in rows])
        assert np.median(np.diff(t)) == pytest.approx(0.1, abs=0.02)
        assert (logs / f"flight-{sysid}.tlog").stat().st_size > 10_000

    # Formation precision from the stub's ground truth, never the daemons' estimates.
    rows = np.array([(t, s, *m.origin.to_enu(lat, lon, alt)) for t, s, lat, lon, alt in team.truth.rows])
    times = np.unique(rows[:, 0])
    sel = times[(times >= t4 + 30.0) & (times <= t4 + 60.0)]
    d0 = m.formation.d0
    errs, seps = [], []
    for tt in sel[::5]:
        P = rows[rows[:, 0] == tt][:, 2:5]
        if len(P) != N:
            continue
        D = np.linalg.norm(P[:, None, :2] - P[None, :, :2], axis=2)
        errs.extend(abs(D[i, j] - d0) for i in range(N) for j in range(i + 1, N))  # N = 3: all neighbours
        D3 = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2)
        seps.append(D3[np.triu_indices(N, 1)].min())
    assert len(errs) > 30
    p95 = float(np.percentile(errs, 95))
    assert p95 <= 2.0, f"phase-4 pair error p95 {p95:.2f} m"
    assert min(seps) >= m.safety.min_separation
    assert math.isfinite(p95)


@pytest.fixture
def team5(tmp_path: Path) -> Iterator[Team]:
    """The team at 5x: a daemon's restart (Python, Zenoh, the preflight, 1.5 s listening for a
    twin: about 4.5 s of wall time) then takes 23 s of the swarm's time, within the 45 s its
    peers keep a silent member's slot (at 10x it took 47 s and the peers had dropped it)."""
    with Team(tmp_path, speedup=5.0) as t:
        yield t


@pytest.mark.exclusive
def test_a_daemon_killed_and_restarted_in_flight_rejoins_without_phase_0(team5: Team) -> None:
    """A restart in flight: the restarted daemon takes GUIDED where the aircraft is and the
    team's phase and epoch from its peers' states; no WP0 leg, no take-off."""
    team, speedup = team5, team5.speedup
    res = team.go_when_ready()
    assert not res.missing
    wait_until(lambda: all(p >= 3 for p in team.phases().values()), timeout=600 / speedup + 60,
               what="every agent in phase 3", check=team.alive)
    v = team.swarm.vehicle(2)
    epoch = team.cmd.states()[1].epoch
    before = dict(v.stats.commands)
    team.procs[2].kill()  # no LOITER, no goodbye: the aircraft flies on its last GUIDED setpoints
    team.procs[2].wait(timeout=10)
    killed_at, seq = team.swarm.now, team.cmd.states()[2].seq
    team.start(2, run=1)

    def rejoined() -> bool:
        s = team.cmd.states().get(2)
        return s is not None and s.seq < seq and s.epoch == epoch and s.phase >= 3
    wait_until(rejoined, timeout=30, what="the restarted daemon in the team's phase and epoch", check=team.alive)
    back_after = team.swarm.now - killed_at
    # Its start-up and a few ticks, within the peers' hold-off (45 s): in their formation again.
    assert back_after <= 40.0, f"back in the team's phase {back_after:.1f} s after the kill"
    wait_until(lambda: team.cmd.states()[2].team == 0b111, timeout=10, what="its team mask the whole team",
               check=team.alive)
    wait_until(lambda: all(p == 4 for p in team.phases().values()) and team.cmd.states()[2].seq < seq,
               timeout=900 / speedup + 60, what="every agent in phase 4 with the restarted daemon",
               check=team.alive)
    sent = {c: n - before.get(c, 0) for c, n in v.stats.commands.items() if n != before.get(c, 0)}
    # Not through Phase 0 again: no take-off, no arming, no WP0 leg; GUIDED asked at most a few
    # times (not at all when the aircraft was still in it), the rest GUIDED setpoints and streams.
    assert MavCmd.DO_REPOSITION not in sent and MavCmd.COMPONENT_ARM_DISARM not in sent, sent
    assert sent.get(MavCmd.DO_SET_MODE, 0) <= 3, sent
    assert sent.get(MavCmd.GUIDED_CHANGE_SPEED, 0) > 10, sent
    assert team.swarm.autopilots[1].mode == PlaneMode.GUIDED  # flying the team's law
    for p in team.procs.values():
        p.send_signal(signal.SIGTERM)
    assert team.procs[2].wait(timeout=20) == 0
    summary = json.loads((team.tmp / "logs-run1" / "daemon-2.json").read_text())
    phases = [p for p, _ in summary["phases"]]
    assert 1 not in phases and 2 not in phases and phases[-1] == 4, summary["phases"]
