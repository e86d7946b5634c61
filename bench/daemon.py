"""Benchmark of `vl-onboard`: telemetry-in to command-out latency of real daemons against the stub.

For each speedup, N stub vehicles run in this process (real MAVLink 2 over TCP) and N daemons
run as their own processes (``python -m onboard.adapters.cli``), meshed over Zenoh on loopback, flying
the paper's mission for ``--seconds`` of wall clock (take-off, then the waiting circle: phase 1
runs the whole coordination law against live peers). Then SIGTERM, and figures:

* latency per tick, as each daemon records it (``daemon-<sysid>.json`` "latency_ms", written on
  exit: from the GLOBAL_POSITION_INT handed to the loop to the commands sent and the state
  published), p50/p99/max over the daemons;
* the same seen from outside: in the stub, the wall time from sending a GLOBAL_POSITION_INT to
  receiving the first GUIDED_CHANGE_* that follows it on that link (the daemon's MAVLink parse,
  its tick, both sockets and the stub's own loop). Only ticks that send a setpoint count (the
  command budget skips unchanged ones), and it is a lower bound when a daemon falls behind by
  more than one position period (it then answers an older position): ticks per second says
  whether it kept up (10 per simulated second);
* ticks per second and CPU (% of one core, from /proc/<pid>/stat) per daemon.

Target: p99 < 20 ms (a 10 Hz loop must finish well inside its 100 ms).

    .venv/bin/python bench/daemon.py [--speedups 1,10] [--seconds 60] [-n 3]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.ardupilot import MavCmd  # noqa: E402
from protocol.keys import write_key_file  # noqa: E402
from protocol.shared.zenoh_session import loopback_config_text  # noqa: E402
from sitl.arduplane import failsafe_params  # noqa: E402
from sitl.mavlink_server import MSG_GLOBAL_POSITION_INT, Swarm, VehicleServer, start_in_thread  # noqa: E402
from sitl.ports import free_ports  # noqa: E402

MISSION = ROOT / "examples" / "paper.toml"
GUIDED_CHANGE = (MavCmd.GUIDED_CHANGE_SPEED, MavCmd.GUIDED_CHANGE_ALTITUDE, MavCmd.GUIDED_CHANGE_HEADING)
TARGET_P99_MS = 20.0


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc (Linux)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def instrument(v: VehicleServer, out: list[float]) -> None:
    """Time, on the stub's side, each position sent to the first setpoint that answers it.

    Bench-only: instance attributes shadow the server's methods; both run on the stub's loop.
    """
    last: list[float | None] = [None]
    send, command = v._send, v._command

    def _send(client: Any, msg: Any) -> None:
        send(client, msg)
        if msg.get_msgId() == MSG_GLOBAL_POSITION_INT:
            last[0] = time.perf_counter()

    def _command(client: Any, m: Any, cmd: int, *rest: Any) -> None:
        if cmd in GUIDED_CHANGE and last[0] is not None:
            out.append((time.perf_counter() - last[0]) * 1e3)
            last[0] = None  # the other setpoints of the same tick are not new answers
        command(client, m, cmd, *rest)

    v._send, v._command = _send, _command  # type: ignore[method-assign]


def run(n: int, speedup: float, seconds: float, tmp: Path) -> dict[str, Any]:
    base = free_ports(n, step=10)[0]
    # Settle 2 s rather than ArduPlane's ~20 s: the minute measured is mostly flight, not boot.
    # The GCS failsafe, as on any aircraft vl-onboard flies (it refuses to fly without).
    swarm = Swarm(n, base_port=base, speedup=speedup, settle_s=2.0, arm_delay_s=1.0, params=failsafe_params(speedup))
    external: list[float] = []
    for v in swarm.vehicles:
        instrument(v, external)
    h = start_in_thread(swarm)
    key = tmp / "swarm.key"
    write_key_file(key)
    endpoints = [f"tcp/127.0.0.1:{p}" for p in free_ports(n)]
    logs = tmp / "logs"
    procs: dict[int, subprocess.Popen] = {}
    try:
        for i in range(n):
            sysid = i + 1
            conf = tmp / f"zenoh-{sysid}.json5"
            conf.write_text(loopback_config_text([endpoints[i]], [e for e in endpoints if e != endpoints[i]]))
            procs[sysid] = subprocess.Popen(
                [sys.executable, "-m", "onboard.adapters.cli", "--mission", str(MISSION), "--mavlink",
                 f"tcp:127.0.0.1:{base + 10 * i}", "--sysid", str(sysid), "--key-file", str(key),
                 "--zenoh-config", str(conf), "--log-dir", str(logs)],
                stdout=(tmp / f"d{sysid}.out").open("w"), stderr=subprocess.STDOUT, cwd=ROOT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )
        deadline = time.monotonic() + 60.0
        while not all((logs / f"events-{s}.jsonl").exists() for s in procs):
            for s, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"vl-onboard {s} exited: {(tmp / f'd{s}.out').read_text()[-2000:]}")
            if time.monotonic() > deadline:
                raise RuntimeError("daemons did not start within 60 s")
            time.sleep(0.05)
        external.clear()  # from here on, every daemon is in its loop
        w0 = time.monotonic()
        cpu0 = {s: cpu_seconds(p.pid) for s, p in procs.items()}
        while time.monotonic() < w0 + seconds:
            time.sleep(0.2)
        cpu1 = {s: cpu_seconds(p.pid) for s, p in procs.items()}
        wall = time.monotonic() - w0
        ext = np.array(external)
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        codes = {s: p.wait(30) for s, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        h.stop()
    per = {}
    for s in procs:
        summary = json.loads((logs / f"daemon-{s}.json").read_text())
        per[s] = {"latency": summary["latency_ms"], "ticks": summary["ticks"], "cpu": (cpu1[s] - cpu0[s]) / wall,
                  "phase": summary["phases"][-1][0] if summary["phases"] else None, "exit": codes[s]}
    return {"n": n, "speedup": speedup, "wall": wall, "per": per, "external": ext,
            "stub_lag_ms": swarm.max_tick_lag * 1e3}


def report(r: dict[str, Any]) -> bool:
    per, ext = r["per"], r["external"]
    p50 = max(d["latency"]["p50"] for d in per.values())
    p99 = max(d["latency"]["p99"] for d in per.values())
    ok = p99 < TARGET_P99_MS and all(d["exit"] == 0 for d in per.values())
    print(f"daemon bench: {r['n']} daemons, speedup {r['speedup']:g} ({10 * r['speedup']:g} positions/s each), "
          f"{r['wall']:.0f} s wall ({os.cpu_count()} CPUs)")
    for s, d in per.items():
        lat = d["latency"]
        print(f"  sysid {s}: tick latency p50 {lat['p50']:6.2f} ms  p99 {lat['p99']:6.2f} ms  max {lat['max']:7.2f} ms"
              f"  ({lat['n']} ticks, {d['ticks'] / r['wall']:5.1f} ticks/s)  CPU {100 * d['cpu']:5.1f} %"
              f"  phase {d['phase']}  exit {d['exit']}")
    if ext.size:
        print(f"  outside (stub: position sent -> first setpoint back): p50 {np.percentile(ext, 50):.2f} ms"
              f"  p99 {np.percentile(ext, 99):.2f} ms  max {ext.max():.2f} ms  ({ext.size} answers)")
    else:
        print("  outside: no setpoint seen")
    print(f"  stub's worst tick lag {r['stub_lag_ms']:.1f} ms")
    print(f"  verdict (worst daemon p50 {p50:.2f} ms, p99 {p99:.2f} ms; target p99 < {TARGET_P99_MS:g} ms): "
          f"{'PASS' if ok else 'FAIL'}", flush=True)
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--speedups", default="1,10", help="comma-separated stub speedups (default 1,10)")
    ap.add_argument("--seconds", type=float, default=60.0, help="wall seconds measured per speedup")
    ap.add_argument("-n", type=int, default=3, help="vehicles and daemons (default 3)")
    a = ap.parse_args()
    ok = True
    for s in (float(x) for x in a.speedups.split(",")):
        with tempfile.TemporaryDirectory(prefix="vl-bench-daemon-") as d:
            ok = report(run(a.n, s, a.seconds, Path(d))) and ok
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
