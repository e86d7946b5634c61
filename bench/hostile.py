"""Benchmark of hostile input on Zenoh: a keyless flood from another process, and 1 MB payloads.

Set-up, as tests/onboard/adapters/test_onboard_integration.py: N stub vehicles in this process
(real MAVLink 2 over TCP, ``--speedup``), N ``vl-onboard`` daemons as their own processes,
meshed over Zenoh on loopback (explicit endpoints, multicast scouting off), the operator's
``go`` sent through the real peer layer when every agent is ready. The mission is flown twice:
calm, then with an attacker process (this script, ``--attacker flood``) that holds no key and
connects to every daemon from their start to the end, putting as fast as it can: states of
the right size and header on every member's key (only the tag gives them away), garbage of
random lengths, misplaced headers, commands, states on keys that are no sysid, and ``alive/2``
declared and dropped at 50 Hz.

Figures:

* the attack: messages put per second (what the attacker managed), and what the daemons
  counted per second (their summary's decode + auth counters; the rest never reached them);
* tick rate: each daemon's ticks per second of the autopilot's clock from ``go`` to the end
  (``ticks-<sysid>.csv``; nominal 10 Hz), target >= 9 Hz; N flaps: changes of N after ``go``;
* formation: the phase-4 pair error p95 from the stub's truth, 30 to 60 s after the team
  entered phase 4, flooded / calm, target <= 1.5x;
* memory: a receiving process (this script, ``--receiver``: one PeerLink, the daemon's
  receive path without the rest of the daemon) before and after ``--big`` payloads of 1 MB on
  a member's state key and on the command key: RSS growth, target <= 20 MB.

    .venv/bin/python bench/hostile.py [--speedup 3] [-n 3] [--big 300] [--skip-mission]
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

from protocol.keys import write_key_file  # noqa: E402
from protocol.shared.zenoh_session import loopback_config_text  # noqa: E402
from sitl.arduplane import failsafe_params  # noqa: E402
from sitl.ports import free_ports  # noqa: E402

MISSION = ROOT / "examples" / "paper.toml"
SWARM = "paper"  # examples/paper.toml [team] name
TARGET_HZ = 9.0
TARGET_P95_RATIO = 1.5
TARGET_RSS_MB = 20.0
RECEIVER_KEY = bytes(range(3, 35))


# ---------------------------------------------------------------------- the attacker
def attacker(kind: str, connect: list[str], team: list[int], big: int) -> None:
    """Keyless: flood until SIGTERM (``flood``), or ``big`` 1 MB payloads (``big``); print counts."""
    import zenoh

    from protocol.keyspace import alive_key, cmd_key, state_key
    from protocol.messages import MsgType, size_of
    from protocol.shared.zenoh_session import ZenohSettings, open_session

    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    session = open_session(ZenohSettings(connect=tuple(connect)))
    sent = 0
    t0 = time.monotonic()
    if kind == "big":
        payload = b"\x02\x01" + bytes([team[0]]) + bytes(1_000_000)
        block = zenoh.CongestionControl.BLOCK  # every one delivered: the memory figure is for all
        for i in range(big):
            session.put(state_key(SWARM, team[0]) if i % 2 == 0 else cmd_key(SWARM), payload, congestion_control=block)
            sent += 1
        # The control, last on the same session: once it is counted, every 1 MB one has arrived
        # (on another key: Zenoh's rate limit would drop it right after the others on theirs).
        control = b"\x02\x01" + bytes([team[1]]) + bytes(size_of(MsgType.STATE) - 3)
        session.put(state_key(SWARM, team[1]), control, congestion_control=block)
    else:
        drop = zenoh.CongestionControl.DROP
        pubs = [session.declare_publisher(state_key(SWARM, k), congestion_control=drop) for k in team]
        pubs.append(session.declare_publisher(cmd_key(SWARM), congestion_control=drop))
        pubs += [session.declare_publisher(f"vlswarm/{SWARM}/state/{t}", congestion_control=drop)
                 for t in ("\u0662", "\u00b2", "007")]  # fmt: skip
        s_size, c_size = size_of(MsgType.STATE), size_of(MsgType.COMMAND)
        rnd = os.urandom(4096)
        payloads = [
            *(b"\x02\x01" + bytes([k]) + rnd[k:k + s_size - 3] for k in team),  # right header: only the tag
            rnd[:17], rnd[100:400],  # garbage of other lengths
            b"\x02\x02\xff" + rnd[:c_size - 3],  # a command's size and header
            b"\x02\x01\xfe" + rnd[:s_size - 3],  # misplaced: another sysid's header
        ]
        token = None
        next_toggle = time.monotonic()
        i = 0
        while not stop[0]:
            for p in pubs:
                p.put(payloads[i % len(payloads)])
                i += 1
            sent += len(pubs)
            if sent % 1000 < len(pubs):
                now = time.monotonic()
                if now >= next_toggle:  # alive/2 at 50 Hz: declared, then dropped
                    next_toggle = now + 0.01
                    if token is None:
                        token = session.liveliness().declare_token(alive_key(SWARM, 2))
                    else:
                        token.undeclare()
                        token = None
    wall = time.monotonic() - t0
    session.close()
    print(json.dumps({"sent": sent, "wall": wall}), flush=True)


# ---------------------------------------------------------------------- the receiver
def receiver(listen: str) -> None:
    """One PeerLink (sysid 1 of team 1-3) listening on ``listen``; prints its counters and RSS
    as one JSON line every 0.2 s until stdin closes."""
    import threading

    from onboard.adapters.peers import PeerLink, PeerLinkConfig
    from protocol.shared.zenoh_session import ZenohSettings

    cfg = PeerLinkConfig(swarm=SWARM, sysid=1, team=frozenset({1, 2, 3}), zenoh=ZenohSettings(listen=(listen,)))
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    with PeerLink(cfg, RECEIVER_KEY) as link:
        while not done.wait(0.2):
            c = link.counters()
            print(json.dumps({"oversize": c["oversize"], "auth": c["auth"], "rss_kb": rss_kb(os.getpid())}),
                  flush=True)


def rss_kb(pid: int) -> int:
    """Resident set size of a process, KiB (Linux /proc)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def memory(n_big: int) -> dict[str, Any]:
    """RSS of a receiving process before and after ``n_big`` 1 MB payloads."""
    listen = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    rx = subprocess.Popen([sys.executable, __file__, "--receiver", listen], stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    assert rx.stdout is not None and rx.stdin is not None
    try:
        def line() -> dict[str, Any]:
            text = rx.stdout.readline()  # type: ignore[union-attr]
            if not text:
                raise RuntimeError("the receiver exited")
            return dict(json.loads(text))

        first = line()
        for _ in range(10):  # 2 s: Zenoh and the link settled
            first = line()
        att = subprocess.run([sys.executable, __file__, "--attacker", "big", "--connect", listen, "--team", "2,3",
                              "--big", str(n_big)], capture_output=True, text=True, cwd=ROOT, timeout=300)  # fmt: skip
        if att.returncode != 0:
            raise RuntimeError(f"attacker failed: {att.stderr[-2000:]}")
        sent = json.loads(att.stdout.strip().splitlines()[-1])
        deadline = time.monotonic() + 60
        cur = line()
        while cur["auth"] < 1 and time.monotonic() < deadline:
            cur = line()
        peak = cur["rss_kb"]
        for _ in range(15):  # 3 s after the last one
            cur = line()
            peak = max(peak, cur["rss_kb"])
        if cur["auth"] < 1:
            raise RuntimeError("the control state after the 1 MB payloads never arrived")
        return {"sent": sent["sent"], "wall": sent["wall"], "counted": cur["oversize"], "rss0_kb": first["rss_kb"],
                "rss1_kb": cur["rss_kb"], "peak_kb": peak}
    finally:
        rx.stdin.close()
        try:
            rx.wait(10)
        except subprocess.TimeoutExpired:
            rx.kill()


# ---------------------------------------------------------------------- the mission
def mission(n: int, speedup: float, flood: bool, tmp: Path) -> dict[str, Any]:
    """Fly the mission to 60 s of phase 4; with ``flood``, under the attacker from the start."""
    from onboard.mission import load
    from protocol.commander import Commander
    from protocol.freshness import FreshnessConfig
    from protocol.messages import AckResult, CommandCode
    from protocol.shared.zenoh_session import ZenohSettings, open_session
    from sitl.mavlink_server import Swarm, start_in_thread
    from sitl.truth import TruthRecorder

    m = load(MISSION)
    base = free_ports(n, step=10)[0]
    truth = TruthRecorder()
    # The GCS failsafe vl-onboard requires (it refuses to fly without), as the demo sets it.
    swarm = Swarm(n, base_port=base, speedup=speedup, truth=truth, params=failsafe_params(speedup))
    h = start_in_thread(swarm)
    key_file = tmp / "swarm.key"
    write_key_file(key_file)
    endpoints = [f"tcp/127.0.0.1:{p}" for p in free_ports(n)]
    logs = tmp / "logs"
    procs: dict[int, subprocess.Popen] = {}
    att: subprocess.Popen | None = None
    session = cmd = None
    try:
        for i in range(n):
            sysid = i + 1
            conf = tmp / f"zenoh-{sysid}.json5"
            conf.write_text(loopback_config_text([endpoints[i]], [e for e in endpoints if e != endpoints[i]]))
            procs[sysid] = subprocess.Popen(
                [sys.executable, "-m", "onboard.adapters.cli", "--mission", str(MISSION), "--mavlink",
                 f"tcp:127.0.0.1:{base + 10 * i}", "--sysid", str(sysid), "--key-file", str(key_file),
                 "--zenoh-config", str(conf), "--log-dir", str(logs)],
                stdout=(tmp / f"d{sysid}.out").open("w"), stderr=subprocess.STDOUT, cwd=ROOT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )
        if flood:
            att = subprocess.Popen([sys.executable, __file__, "--attacker", "flood", "--connect", ",".join(endpoints),
                                    "--team", ",".join(map(str, range(1, n + 1)))], stdout=subprocess.PIPE,
                                   text=True, cwd=ROOT)  # fmt: skip
        gcs = tmp / "gcs.json5"
        gcs.write_text(loopback_config_text([], endpoints))
        session = open_session(ZenohSettings(config_file=str(gcs)))

        def swarm_time() -> float:
            ts = [s.time_ms * 1e-3 for s in cmd.states().values()]  # type: ignore[union-attr]
            return max(ts) if ts else time.time()

        cmd = Commander(session, m.team.name, bytes.fromhex(key_file.read_text().strip()), clock=swarm_time,
                        freshness=FreshnessConfig(stale_ms=10**9, future_ms=10**9))
        cmd.__enter__()

        def wait(cond: Any, sim_s: float, what: str) -> None:
            deadline = time.monotonic() + sim_s / speedup + 120
            while not cond():
                for s, p in procs.items():
                    if p.poll() is not None:
                        raise RuntimeError(f"vl-onboard {s} exited: {(tmp / f'd{s}.out').read_text()[-2000:]}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"timed out waiting for {what}")
                time.sleep(0.05)

        def states() -> dict[int, Any]:
            return cmd.states()  # type: ignore[union-attr]

        wait(lambda: len(states()) == n and all(s.phase == 1 and s.flags & 4 for s in states().values()),
             600, "every agent ready in phase 1")
        res = cmd.send(CommandCode.GO, range(1, n + 1), timeout=10.0)
        if res.missing or any(a.result != AckResult.ACCEPTED for a in res.acks.values()):
            raise RuntimeError(f"go not accepted: missing {sorted(res.missing)}")
        t_go = swarm.now
        wait(lambda: len(states()) == n and all(s.phase == 4 for s in states().values()), 900, "phase 4")
        t4 = swarm.now
        wait(lambda: swarm.now >= t4 + 60.0, 60, "60 s of phase 4")
        t_end = swarm.now
        attack: dict[str, Any] = {}
        if att is not None:
            att.send_signal(signal.SIGTERM)
            out, _ = att.communicate(timeout=30)
            attack = json.loads(out.strip().splitlines()[-1])
            att = None
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        codes = {s: p.wait(30) for s, p in procs.items()}
    finally:
        if cmd is not None:
            cmd.__exit__(None, None, None)
        if session is not None:
            session.close()
        if att is not None:
            att.kill()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        h.stop()
    per: dict[int, dict[str, Any]] = {}
    for s in procs:
        summary = json.loads((logs / f"daemon-{s}.json").read_text())
        rows = np.genfromtxt(logs / f"ticks-{s}.csv", delimiter=",", names=True)
        t, nn = rows["t"], rows["N"]
        sel = t >= t_go
        flaps = int(np.count_nonzero(np.diff(nn[sel]) != 0))
        per[s] = {"hz": (int(sel.sum()) - 1) / (t[sel][-1] - t[sel][0]), "flaps": flaps, "exit": codes[s],
                  "peers": summary["peers"], "phases": [p for p, _ in summary["phases"]],
                  "latency": summary["latency_ms"]}
    rows = np.array([(tt, s, *m.origin.to_enu(lat, lon, alt)) for tt, s, lat, lon, alt in truth.rows])
    times = np.unique(rows[:, 0])
    errs = []
    for tt in times[(times >= t4 + 30.0) & (times <= t4 + 60.0)][::5]:
        P = rows[rows[:, 0] == tt][:, 2:5]
        if len(P) == n:
            D = np.linalg.norm(P[:, None, :2] - P[None, :, :2], axis=2)
            errs.extend(abs(D[i, j] - m.formation.d0) for i in range(n) for j in range(i + 1, n))
    return {"per": per, "p95": float(np.percentile(errs, 95)), "samples": len(errs), "attack": attack,
            "flood_s": (t_end / speedup) if flood else 0.0, "wall_go_to_end": (t_end - t_go) / speedup}


def report_mission(calm: dict[str, Any], flooded: dict[str, Any], n: int, speedup: float) -> bool:
    print(f"hostile bench: {n} stub vehicles + {n} vl-onboard daemons, speedup {speedup:g}, "
          f"Zenoh on loopback ({os.cpu_count()} CPUs)")
    a = flooded["attack"]
    counted = sum(d["peers"]["decode"] + d["peers"]["auth"] for d in flooded["per"].values())
    print(f"  attacker (keyless, another process): {a['sent']:,} messages in {a['wall']:.0f} s = "
          f"{a['sent'] / a['wall']:,.0f} msg/s put; reaching the daemons and refused: "
          f"{counted / a['wall'] / n:,.0f} msg/s per daemon")
    ok = True
    for name, r in (("calm", calm), ("flooded", flooded)):
        for s, d in r["per"].items():
            p = d["peers"]
            print(f"  {name:8s} sysid {s}: {d['hz']:5.2f} ticks/s of the autopilot's clock, N flaps {d['flaps']}, "
                  f"phases {d['phases']}, latency p99 {d['latency']['p99']:.1f} ms; decode {p['decode']:,} "
                  f"auth {p['auth']:,} bad_keys {p['bad_keys']} oversize {p['oversize']} joins/leaves "
                  f"{p['joins']}/{p['leaves']} callback_errors {p['callback_errors']} exit {d['exit']}")
        print(f"  {name:8s} phase-4 pair error p95 {r['p95']:.2f} m ({r['samples']} pair samples)")
    worst_hz = min(d["hz"] for d in flooded["per"].values())
    ratio = flooded["p95"] / calm["p95"]
    ok = (worst_hz >= TARGET_HZ and ratio <= TARGET_P95_RATIO
          and all(d["exit"] == 0 and d["phases"][-1] == 4 for r in (calm, flooded) for d in r["per"].values()))
    print(f"  verdict: flooded tick rate {worst_hz:.2f} Hz (target >= {TARGET_HZ:g}), p95 {ratio:.2f}x calm "
          f"(target <= {TARGET_P95_RATIO:g}x): {'PASS' if ok else 'FAIL'}", flush=True)
    return ok


def report_memory(r: dict[str, Any]) -> bool:
    growth = (r["rss1_kb"] - r["rss0_kb"]) / 1024
    ok = growth <= TARGET_RSS_MB
    print(f"  memory: {r['sent']} payloads of 1 MB in {r['wall']:.1f} s to one receiving PeerLink process "
          f"(dropped by Zenoh's low-pass filter; {r['counted']} reached the link); "
          f"RSS {r['rss0_kb'] / 1024:.1f} -> {r['rss1_kb'] / 1024:.1f} MB "
          f"(peak {r['peak_kb'] / 1024:.1f}): growth {growth:.1f} MB (target <= {TARGET_RSS_MB:g} MB): "
          f"{'PASS' if ok else 'FAIL'}", flush=True)
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--speedup", type=float, default=3.0, help="stub speedup (default 3)")
    ap.add_argument("-n", type=int, default=3, help="vehicles and daemons (default 3)")
    ap.add_argument("--big", type=int, default=300, help="1 MB payloads sent to the receiver (default 300)")
    ap.add_argument("--skip-mission", action="store_true", help="only the memory figure")
    ap.add_argument("--attacker", choices=("flood", "big"), help=argparse.SUPPRESS)
    ap.add_argument("--receiver", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--connect", default="", help=argparse.SUPPRESS)
    ap.add_argument("--team", default="1,2,3", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.attacker:
        attacker(a.attacker, a.connect.split(","), [int(x) for x in a.team.split(",")], a.big)
        return 0
    if a.receiver:
        receiver(a.receiver)
        return 0
    ok = True
    if not a.skip_mission:
        with tempfile.TemporaryDirectory(prefix="vl-bench-hostile-") as d1, \
                tempfile.TemporaryDirectory(prefix="vl-bench-hostile-") as d2:  # fmt: skip
            calm = mission(a.n, a.speedup, False, Path(d1))
            flooded = mission(a.n, a.speedup, True, Path(d2))
        ok = report_mission(calm, flooded, a.n, a.speedup)
    else:
        print(f"hostile bench: memory only ({os.cpu_count()} CPUs)")
    ok = report_memory(memory(a.big)) and ok
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
