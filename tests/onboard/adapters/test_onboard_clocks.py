"""Two daemons whose autopilot clocks are 3 s apart still fly as a team.

Real processes: two stub vehicles over MAVLink TCP (vehicle 2's SYSTEM_TIME 3 s ahead of
vehicle 1's, ``vl-sitl vehicles --clock-offset 2=3``), two ``vl-onboard`` daemons, Zenoh on
loopback, a ground station's :class:`gcs.view.SwarmView`. Before per-peer offsets every state
was refused as ``future`` or ``stale`` and each flew as a team of one.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import FAILSAFE, PAPER, ROOT, vl_onboard, wait_until

from gcs.cli import render
from gcs.view import SwarmView
from protocol.keys import write_key_file
from protocol.messages import Health
from protocol.shared.zenoh_session import ZenohSettings, loopback_config_text, open_session
from sitl.cli import build_parser as sitl_parser
from sitl.mavlink_server import Swarm, start_in_thread
from sitl.ports import free_ports

MISSION = PAPER
SPEEDUP = 5.0
OFFSET = 3.0  # s: vehicle 2's clock ahead of vehicle 1's


class Pair:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        base = free_ports(2, step=10)[0]
        self.swarm = Swarm(2, base_port=base, speedup=SPEEDUP, clock_offsets={2: OFFSET}, params=FAILSAFE)
        self.thread = start_in_thread(self.swarm)
        key_file = tmp / "swarm.key"
        write_key_file(key_file)
        self.key = bytes.fromhex(key_file.read_text().strip())
        endpoints = [f"tcp/127.0.0.1:{p}" for p in free_ports(2)]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.procs: dict[int, subprocess.Popen] = {}
        for i, sysid in enumerate((1, 2)):
            conf = tmp / f"zenoh-{sysid}.json5"
            conf.write_text(loopback_config_text([endpoints[i]], [e for e in endpoints if e != endpoints[i]]))
            self.procs[sysid] = subprocess.Popen(
                vl_onboard(MISSION, base + 10 * i, sysid, key_file, conf, tmp / "logs"),
                stdout=(tmp / f"d{sysid}.out").open("w"), stderr=subprocess.STDOUT, env=env, cwd=ROOT,
            )
        gcs = tmp / "gcs.json5"
        gcs.write_text(loopback_config_text([], endpoints))
        self.session = open_session(ZenohSettings(config_file=str(gcs)))
        self.view = SwarmView(self.session, "paper", self.key)
        self.view.__enter__()

    def alive(self) -> None:
        for sysid, p in self.procs.items():
            if p.poll() is not None:
                pytest.fail(f"vl-onboard {sysid} exited with {p.returncode}:\n"
                            + (self.tmp / f"d{sysid}.out").read_text()[-3000:])

    def close(self) -> None:
        self.view.__exit__(None, None, None)
        self.session.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        self.thread.stop()


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[Pair]:
    p = Pair(tmp_path)
    try:
        yield p
    finally:
        p.close()


@pytest.mark.integration
@pytest.mark.timeout(300)
@pytest.mark.exclusive
def test_clocks_three_seconds_apart_fly_as_one_team(pair: Pair) -> None:
    view = pair.view

    def in_phase_1_with_peer() -> bool:
        agents = view.agents()
        return all(
            k in agents and agents[k].state is not None and agents[k].state.phase >= 1
            and agents[k].status is not None and agents[k].status.peers == 1
            for k in (1, 2)
        )

    # Take-off and the climb to WP0 take ~100 s of simulated time.
    wait_until(in_phase_1_with_peer, 300 / SPEEDUP + 60, "both daemons in phase 1, each with its peer", pair.alive)
    # 60 s of simulated time on the waiting circle: each status must show its peer, not alone.
    t1 = pair.swarm.now
    seen: dict[int, list] = {1: [], 2: []}

    def collect() -> bool:
        for k in (1, 2):
            a = view.agent(k)
            if a is not None and a.status is not None and (not seen[k] or seen[k][-1].seq != a.status.seq):
                seen[k].append(a.status)
        return pair.swarm.now >= t1 + 60.0

    wait_until(collect, 60 / SPEEDUP + 30, "60 s of phase 1", pair.alive)
    for k in (1, 2):
        seen[k] = seen[k][1:]  # the first may have been sent before its peer reached phase 1
        assert len(seen[k]) >= 40, f"sysid {k}: {len(seen[k])} statuses in 60 s"
        bad = [(i, s.peers, s.health, s.phase) for i, s in enumerate(seen[k])
               if s.peers != 1 or s.health & Health.ALONE]
        # A state delayed past the 1-s timeout by a stalled process (at 5x: 200 ms of wall time on
        # a shared machine) may cost a status or two; a clock problem would cost every one.
        assert len(bad) <= 2, f"sysid {k}: statuses (index, peers, health, phase) {bad} of {len(seen[k])}"
    # Each measured the other's clock: 2 is 3 s ahead of 1 (less the best transport delay).
    s1, s2 = seen[1][-1], seen[2][-1]
    assert s1.clock_peer == 2 and abs(s1.clock_offset - OFFSET) < 0.3, s1
    assert s2.clock_peer == 1 and abs(s2.clock_offset + OFFSET) < 0.3, s2
    # The ground station too, relative to whichever it follows.
    off1, off2 = view.clock_offset(1), view.clock_offset(2)
    assert off1 is not None and off2 is not None and abs(off2 - off1 - OFFSET) < 0.3, (off1, off2)
    assert view.rejected()["future"] + view.rejected()["stale"] <= 5, view.rejected()
    from rich.console import Console

    console = Console(width=220, record=True)
    console.print(render(view))
    table = console.export_text()
    assert f"{OFFSET:+.2f}"[:3] in table or f"{-OFFSET:+.2f}"[:3] in table, table

    for p in pair.procs.values():
        p.send_signal(signal.SIGTERM)
    for sysid, p in pair.procs.items():
        assert p.wait(timeout=20) == 0, (pair.tmp / f"d{sysid}.out").read_text()[-2000:]
    logs = pair.tmp / "logs"
    ticks: dict[int, list[dict[str, str]]] = {}
    for sysid in (1, 2):
        with (logs / f"ticks-{sysid}.csv").open() as f:
            ticks[sysid] = [r for r in csv.DictReader(f) if int(r["phase"]) >= 1]
    # From 1 s after both reached phase 1 (times on 1's clock; 2's is OFFSET ahead), each
    # counts the other as a member (N = 2): it was not flying as a team of one.
    both = max(float(ticks[1][0]["t"]), float(ticks[2][0]["t"]) - OFFSET) + 1.0
    for sysid in (1, 2):
        summary = json.loads((logs / f"daemon-{sysid}.json").read_text())
        rej, peers = summary["rejected"], summary["peers"]
        # The peer's states at 10 Hz for 90-odd s accepted; of the rest, a few late ones at 5x on
        # a busy machine (before per-peer offsets: all of them refused).
        assert peers["accepted"] > 600, peers
        assert rej["future"] + rej["stale"] <= 20, rej
        assert rej["replay"] == rej["auth"] == rej["decode"] == rej["foreign"] == 0, rej
        assert peers["clock_refused"] == 0 and peers["clock_warnings"] >= 1, peers
        rows = [r for r in ticks[sysid] if float(r["t"]) >= both + (OFFSET if sysid == 2 else 0.0)]
        alone = sum(1 for r in rows if int(r["N"]) < 2)
        assert len(rows) > 400 and alone <= 0.02 * len(rows), f"sysid {sysid}: {alone} of {len(rows)} ticks alone"
        print(f"sysid {sysid}: accepted {peers['accepted']}, rejected {rej}, resyncs {peers['clock_resyncs']}, "
              f"ticks alone {alone}/{len(rows)}, offset seen {seen[sysid][-1].clock_offset:+.3f} s")


def test_clock_options_of_vl_sitl_vehicles() -> None:
    """--clock-offset/--clock-rate reach the vehicles' SYSTEM_TIME; bad values are refused."""
    p = sitl_parser()
    args = p.parse_args(["vehicles", "-n", "2", "--clock-offset", "2=3", "--clock-rate", "1=1.01"])
    assert args.clock_offset == [(2, 3.0)] and args.clock_rate == [(1, 1.01)]
    for bad in (["--clock-offset", "2"], ["--clock-offset", "x=1"], ["--clock-rate", "1=0"],
                ["--clock-offset", "0=1"]):
        with pytest.raises(SystemExit):
            p.parse_args(["vehicles", *bad])
    s = Swarm(2, unix_epoch=1_700_000_000.0, clock_offsets={2: 3.0}, clock_rates={1: 1.01})
    for ap in s.autopilots:
        ap.advance_to(100.0)
    t1, t2 = (s.vehicle(k).unix_time_us(s.vehicle(k).telemetry()) * 1e-6 for k in (1, 2))
    assert t1 == pytest.approx(1_700_000_000.0 + 101.0, abs=1e-3)  # 1 % fast over 100 s
    assert t2 == pytest.approx(1_700_000_000.0 + 103.0, abs=1e-3)
    with pytest.raises(ValueError, match="sysid 3"):
        Swarm(2, clock_offsets={3: 1.0})
