"""`vl-sitl demo` end to end: real processes, a hostile peer, the report and plots; no orphan left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support import ROOT

from sitl.ports import free_ports

pytestmark = [pytest.mark.integration, pytest.mark.exclusive]

PNG = b"\x89PNG\r\n\x1a\n"


def _children_of(out: Path) -> list[int]:
    """PIDs of processes whose command line names the demo's output directory."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split()[2]
        except OSError:
            continue
        if str(out) in cmd and state != "Z":
            pids.append(int(d.name))
    return pids


def _demo(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "sitl.cli", "demo", "-n", "3", "--speedup", "10", "--out", str(out),
            "--base-port", str(free_ports(3, 10)[0]), "--zenoh-port", str(free_ports(4)[0]), *extra]


def test_demo_completes_under_a_hostile_peer(tmp_path: Path) -> None:
    out = tmp_path / "run"
    t0 = time.monotonic()
    r = subprocess.run(_demo(out, "--hostile"), capture_output=True, text=True, timeout=420, cwd=ROOT)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["completed"]
    tr = rep["transitions"]
    assert tr["1"] < tr["2"] < tr["3"] < tr["4"]
    # The demo's stub flies the ArduPlane-like airframe (its TECS porpoising: sitl/model.py), and
    # is judged as ArduPlane SITL is (issue 10's target): 0.6-2.1 m measured at 10x.
    assert rep["formation"]["pair_error_m"]["p95"] <= 3.0
    assert rep["min_separation_m"] >= rep["geometry"]["safety_m"]
    # What the hostile peer sent was refused and counted, by reason, by the agents.
    sent = json.loads((out / "demo.json").read_text())["hostile_sent"]
    assert sent["garbage"] > 50 and sent["forged_state"] > 50 and sent["forged_go"] > 10 and sent["replayed"] > 50
    rej = rep["rejected"]
    assert rej["decode"] > 50 and rej["auth"] > 50
    assert rej["replay"] + rej["stale"] > 50
    # The forged go (epoch 999) was not obeyed: the team followed the operator's epoch.
    assert all(e["text"] != "operator go epoch 999" for e in rep["events"])
    for name in ("trajectories.png", "distance_to_vl.png", "potential.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 20_000, name
    assert (out / "zenoh.json5").is_file() and (out / "swarm.key").stat().st_mode & 0o077 == 0
    assert "vl-gcs go" in r.stdout and "MAVProxy" in r.stdout
    assert _children_of(out) == []
    print(f"demo wall time {wall:.0f} s")


def test_sigint_stops_every_child(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # SIGINT as an operator's terminal delivers it: a test run started in the background of a
    # shell without job control has SIGINT ignored, and a child inherits that.
    p = subprocess.Popen(_demo(out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    logs = out / "logs"
    deadline = time.monotonic() + 60
    # Wait until every daemon is up and flying its take-off, then interrupt as an operator would.
    while not all((logs / f"ticks-{k}.csv").is_file() for k in (1, 2, 3)):
        assert p.poll() is None, p.stdout.read() if p.stdout else ""
        assert time.monotonic() < deadline, "daemons did not start"
        time.sleep(0.1)
    assert len(_children_of(out)) >= 4  # the vehicles and three daemons
    p.send_signal(signal.SIGINT)
    assert p.wait(timeout=60) == 130
    deadline = time.monotonic() + 10
    while _children_of(out) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _children_of(out) == []
