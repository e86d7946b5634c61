"""A real partition: the Zenoh links of daemon 3 are cut at the TCP level and restored.

Three stub vehicles (10x), three `vl-onboard` processes. Every Zenoh link to and from daemon 3
goes through a TCP relay (sitl/relay.py); 1 and 2 talk directly; gossip and multicast scouting
are off, so nobody finds a way round the relays. The GCS session hears every daemon directly,
which lets the test see each one's team and heard masks while they do not hear each other.
Cut in Phase 2 for 30 s of simulated time: 3 must not advance alone, keep its team of three,
and after the links are restored the team must be one (one phase, one agreed team) again
within the bound measured here.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from support import FAILSAFE, PAPER, ROOT, vl_onboard, wait_until

from onboard.mission import load
from protocol.commander import Commander
from protocol.freshness import FreshnessConfig
from protocol.keys import write_key_file
from protocol.messages import AckResult, CommandCode
from protocol.shared.zenoh_session import ZenohSettings, loopback_config_text, open_session
from sitl.mavlink_server import Swarm, start_in_thread
from sitl.ports import free_ports
from sitl.relay import TcpRelay
from sitl.truth import TruthRecorder

pytestmark = pytest.mark.integration

MISSION = PAPER
SPEEDUP = 10.0
N = 3
CUT_S = 30.0  # simulated
HEAL_BOUND_S = 25.0  # simulated: Zenoh's connect retry backs off to 1 s of wall time, 10 s here
ALL = 0b111


def _config(listen: list[str], connect: list[str]) -> str:
    conf = json.loads(loopback_config_text(listen, connect))
    conf["scouting"]["gossip"] = {"enabled": False}  # else 1 learns 3's real endpoint through 2
    return json.dumps(conf, indent=2) + "\n"


class Team:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.mission = load(MISSION)
        base = free_ports(N, step=10)[0]
        self.truth = TruthRecorder()
        self.swarm = Swarm(N, base_port=base, speedup=SPEEDUP, truth=self.truth, params=FAILSAFE)
        self.thread = start_in_thread(self.swarm)
        key_file = tmp / "swarm.key"
        write_key_file(key_file)
        zp = free_ports(N)
        ep = [f"tcp/127.0.0.1:{p}" for p in zp]
        # Every link that touches 3 goes through a relay: to 3, and from 3 to 1 and to 2.
        self.relays = [TcpRelay(zp[2]), TcpRelay(zp[0]), TcpRelay(zp[1])]
        to3, to1, to2 = (r.endpoint for r in self.relays)
        connect = {1: [ep[1], to3], 2: [ep[0], to3], 3: [to1, to2]}
        self.procs: dict[int, subprocess.Popen] = {}
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        for sysid in range(1, N + 1):
            conf = tmp / f"zenoh-{sysid}.json5"
            conf.write_text(_config([ep[sysid - 1]], connect[sysid]))
            self.procs[sysid] = subprocess.Popen(
                vl_onboard(MISSION, base + 10 * (sysid - 1), sysid, key_file, conf, tmp / "logs"),
                stdout=(tmp / f"d{sysid}.out").open("w"), stderr=subprocess.STDOUT, env=env, cwd=ROOT,
            )
        gcs = tmp / "gcs.json5"
        gcs.write_text(_config([], ep))
        self.session = open_session(ZenohSettings(config_file=str(gcs)))
        self.cmd = Commander(self.session, self.mission.team.name, bytes.fromhex(key_file.read_text().strip()),
                             clock=self._swarm_time, freshness=FreshnessConfig(stale_ms=10**9, future_ms=10**9))
        self.cmd.__enter__()

    def _swarm_time(self) -> float:
        ts = [s.time_ms * 1e-3 for s in self.cmd.states().values()]
        return max(ts) if ts else time.time()

    def alive(self) -> None:
        for sysid, p in self.procs.items():
            if p.poll() is not None:
                pytest.fail(f"vl-onboard {sysid} exited with {p.returncode}:\n" +
                            (self.tmp / f"d{sysid}.out").read_text()[-3000:])

    def states(self):
        return self.cmd.states()

    def close(self) -> None:
        self.cmd.__exit__(None, None, None)
        self.session.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        for r in self.relays:
            r.close()
        self.thread.stop()


@pytest.fixture
def team(tmp_path: Path) -> Iterator[Team]:
    t = Team(tmp_path)
    try:
        yield t
    finally:
        t.close()


@pytest.mark.exclusive
def test_a_real_partition_is_ridden_out_and_healed(team: Team) -> None:
    ready = 4  # Flag.READY
    wait_until(lambda: len(team.states()) == N and all(
        s.phase == 1 and s.flags & ready and s.heard == ALL for s in team.states().values()),
        timeout=600 / SPEEDUP + 60, what="every agent ready in phase 1, hearing the others", check=team.alive)
    assert all(r.connections >= 1 for r in team.relays)  # the links to and from 3 are the relays'
    res = team.cmd.send(CommandCode.GO, range(1, N + 1), timeout=10.0)
    assert not res.missing and all(a.result == AckResult.ACCEPTED for a in res.acks.values())
    wait_until(lambda: all(s.phase == 2 for s in team.states().values()), timeout=30,
               what="every agent in phase 2", check=team.alive)

    for r in team.relays:
        r.cut()
    t_cut = team.swarm.now
    # The cut is real: 3 hears only itself, 1 and 2 only each other.
    wait_until(lambda: team.states()[3].heard == 0b100 and team.states()[1].heard == team.states()[2].heard == 0b011,
               timeout=10 * 1.0 + 10, what="daemon 3 cut off", check=team.alive)
    seen: list[tuple[int, int, int]] = []  # (sysid, phase, team mask) during the cut

    def watch() -> None:
        team.alive()
        seen.extend((k, s.phase, s.team) for k, s in team.states().items())

    wait_until(lambda: team.swarm.now >= t_cut + CUT_S, timeout=CUT_S / SPEEDUP + 30,
               what=f"{CUT_S:g} s of the cut", check=watch)
    three = [(p, m) for k, p, m in seen if k == 3]
    assert three and {p for p, _ in three} == {2}, "the minority advanced alone"
    assert {m for _, m in three} == {ALL}, "3's team changed while cut off (its ghosts are 1 and 2)"
    assert {m for k, _, m in seen} == {ALL}

    for r in team.relays:
        r.restore()
    t_heal = team.swarm.now

    def one_team() -> bool:
        st = team.states().values()
        return (len({s.phase for s in st}) == 1 and {s.team for s in st} == {ALL}
                and all(s.heard == ALL for s in st))

    wait_until(one_team, timeout=60, what="one team after the links are restored", check=team.alive)
    healing = team.swarm.now - t_heal
    print(f"\nreal partition of daemon 3 in phase 2: healed in {healing:.1f} s simulated")
    assert healing <= HEAL_BOUND_S
    wait_until(lambda: all(s.phase == 4 for s in team.states().values()), timeout=900 / SPEEDUP + 60,
               what="every agent in phase 4", check=team.alive)

    # Judged from the stub's truth: never closer than safety.min_separation.
    m = team.mission
    rows = np.array([(t, s, *m.origin.to_enu(lat, lon, alt)) for t, s, lat, lon, alt in team.truth.rows])
    seps = []
    for tt in np.unique(rows[:, 0])[::10]:
        P = rows[rows[:, 0] == tt][:, 2:5]
        if len(P) == N:
            D = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2)
            seps.append(D[np.triu_indices(N, 1)].min())
    assert seps and min(seps) >= m.safety.min_separation
