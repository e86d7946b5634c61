"""Benchmark of the peer link: N agents publishing 10 Hz signed states over real Zenoh.

Each agent is a real :class:`onboard.adapters.peers.PeerLink` with its own Zenoh session (so every
state is signed, sent, received, authenticated and checked by every other agent), the
agents spread over a few worker processes. Topologies:

* ``router`` (default): one Zenoh router (a Python session in router mode, in the parent
  process) and every agent a client of it -- how a swarm bigger than a handful is deployed;
* ``mesh``: every agent a peer, listening on its own port and connecting to the first one;
  Zenoh's gossip completes the mesh (N(N-1)/2 links).

Figures: delivery ratio (states received by each agent from each other agent / states
sent, over the measurement window), one-way latency p50/p99/max (receiver's clock minus the
state's millisecond timestamp: includes up to +-0.5 ms of rounding), and CPU per agent
(worker processes' user+system time over the window divided by the agents they host; the
router's own CPU is printed apart). Targets (docs/design.md, "Performance targets"): delivery >= 99.9 %, p99 < 20 ms.

    .venv/bin/python bench/peers.py [--agents 50] [--procs 4] [--duration 10] [--topology router]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import sys
import threading
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

KEY = bytes(range(7, 39))
SWARM = "bench"


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _worker(
    sysids: list[int],
    n_agents: int,
    settings_of: dict[int, Any],
    rate: float,
    ctrl: Any,
    out: Any,
) -> None:
    import numpy as np

    from onboard.adapters.peers import PeerLink, PeerLinkConfig
    from protocol.keyspace import sysid_of

    window: list[float] = [float("inf"), float("-inf")]  # [start, end] UNIX s, set by parent
    lat_lock = threading.Lock()

    class BenchLink(PeerLink):
        """Records, per accepted state, its latency and (sender, seq) -- bench-only hook."""

        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            self.latencies: list[float] = []
            self.received: dict[int, set[int]] = {}

        def _on_state(self, sample: Any) -> None:
            super()._on_state(sample)
            t = time.time()
            try:
                sid = sysid_of(str(sample.key_expr))
            except Exception:
                return
            entry = self._peers.get(sid)
            if entry is None:
                return
            st = entry[0]
            ts = st.time_ms * 1e-3
            if window[0] <= ts <= window[1]:
                seen = self.received.setdefault(sid, set())
                if st.seq not in seen:
                    seen.add(st.seq)
                    with lat_lock:
                        self.latencies.append(t - ts)

    team = frozenset(range(1, n_agents + 1))
    links: dict[int, BenchLink] = {}
    for k in sysids:
        cfg = PeerLinkConfig(swarm=SWARM, sysid=k, team=team, zenoh=settings_of[k])
        links[k] = BenchLink(cfg, KEY)
        links[k].open()

    sent: dict[int, list[int]] = {k: [] for k in sysids}
    stop = threading.Event()
    period = 1.0 / rate

    def publisher() -> None:
        # Agents are not synchronised in reality: spread their ticks over the period.
        t0 = time.monotonic()
        nxt = {k: t0 + period * ((k - 1) / n_agents) for k in sysids}
        while not stop.is_set():
            k = min(nxt, key=nxt.__getitem__)
            delay = nxt[k] - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            st = links[k].publish_state(lat=43.5, lon=1.45, alt=150.0, vn=15.0, ve=0.0, vd=0.0,
                                        phase=1)  # fmt: skip
            if window[0] <= st.time_s <= window[1]:
                sent[k].append(st.seq)
            nxt[k] += period

    th = threading.Thread(target=publisher, daemon=True)
    th.start()
    # Tell the parent when every local agent hears every other agent.
    deadline = time.monotonic() + 60
    while any(len(link.view()) < n_agents - 1 for link in links.values()):
        if time.monotonic() > deadline:
            out.put(("error", f"mesh incomplete: {[len(x.view()) for x in links.values()]}"))
            return
        time.sleep(0.05)
    out.put(("ready", os.getpid()))
    start, end = ctrl.get()
    window[0], window[1] = start, end
    while time.time() < start:
        time.sleep(0.01)
    cpu0 = _cpu()
    while time.time() < end:
        time.sleep(0.05)
    cpu1 = _cpu()
    time.sleep(0.5)  # let the last states of the window arrive
    stop.set()
    th.join()
    received = {k: {s: len(v) for s, v in link.received.items()} for k, link in links.items()}
    lat = np.array([x for link in links.values() for x in link.latencies], dtype=np.float64)
    rej = {k: link.rejected() for k, link in links.items()}
    for link in links.values():
        link.close()
    out.put(("result", {"sent": {k: len(v) for k, v in sent.items()}, "received": received,
                        "lat": lat, "cpu": cpu1 - cpu0, "agents": len(sysids), "rejected": rej}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--procs", type=int, default=4, help="worker processes hosting the agents")
    ap.add_argument("--duration", type=float, default=10.0, help="measurement window, s")
    ap.add_argument("--warmup", type=float, default=2.0)
    ap.add_argument("--rate", type=float, default=10.0, help="states per second per agent")
    ap.add_argument("--topology", choices=("router", "mesh"), default="router")
    ap.add_argument("--rx-threads", type=int, default=0,
                    help="Zenoh RX worker threads per worker process (0: Zenoh's default)")
    args = ap.parse_args(argv)
    if args.rx_threads > 0:
        # Read by Zenoh when a process starts: the spawned workers inherit it.
        os.environ["ZENOH_RUNTIME"] = f"(rx: (worker_threads: {args.rx_threads}))"

    import numpy as np

    from protocol.shared.zenoh_session import ZenohSettings, open_session
    from sitl.ports import free_ports

    n = args.agents
    router = None
    if args.topology == "router":
        rport = free_ports(1)[0]
        ep = f"tcp/127.0.0.1:{rport}"
        router = open_session(ZenohSettings(mode="router", listen=(ep,)))
        settings_of = {k: ZenohSettings(mode="client", connect=(ep,)) for k in range(1, n + 1)}
    else:
        ports = {k: free_ports(1)[0] for k in range(1, n + 1)}
        first = f"tcp/127.0.0.1:{ports[1]}"
        settings_of = {
            k: ZenohSettings(listen=(f"tcp/127.0.0.1:{ports[k]}",),
                             connect=() if k == 1 else (first,))
            for k in range(1, n + 1)
        }
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    groups = [list(range(1 + i, n + 1, args.procs)) for i in range(args.procs)]
    groups = [g for g in groups if g]
    ctrls = [ctx.Queue() for _ in groups]
    procs = [
        ctx.Process(target=_worker, args=(g, n, {k: settings_of[k] for k in g}, args.rate, c, out))
        for g, c in zip(groups, ctrls, strict=True)
    ]
    t_setup = time.monotonic()
    for p in procs:
        p.start()
    ready = 0
    while ready < len(procs):
        kind, val = out.get(timeout=120)
        if kind == "error":
            print("error:", val, file=sys.stderr)
            for p in procs:
                p.terminate()
            return 1
        ready += 1
    setup_s = time.monotonic() - t_setup
    start = time.time() + args.warmup
    end = start + args.duration
    for c in ctrls:
        c.put((start, end))
    while time.time() < start:
        time.sleep(0.01)
    rcpu0 = _cpu()
    while time.time() < end:
        time.sleep(0.05)
    rcpu1 = _cpu()
    results = [out.get(timeout=120)[1] for _ in procs]
    for p in procs:
        p.join(timeout=30)
    if router is not None:
        router.close()

    sent = {k: v for r in results for k, v in r["sent"].items()}
    expected = sum(sent.values()) * (n - 1)
    got = 0
    for r in results:
        for recv in r["received"].values():
            # Count only what was in the senders' windows (a receiver cannot get more).
            got += sum(min(c, sent.get(s, 0)) for s, c in recv.items())
    lat = np.concatenate([r["lat"] for r in results]) * 1000.0
    cpu = sum(r["cpu"] for r in results)
    rejected: dict[str, int] = {}
    for r in results:
        for rej in r["rejected"].values():
            for reason, c in rej.items():
                rejected[reason] = rejected.get(reason, 0) + c
    ratio = got / expected if expected else 0.0
    ok = ratio >= 0.999 and float(np.percentile(lat, 99)) < 20.0
    print(f"peers bench: {n} agents, {args.rate:g} Hz, {args.topology}, {len(procs)} worker "
          f"processes, {args.duration:g} s window ({os.cpu_count()} CPUs; set-up {setup_s:.1f} s)")
    print(f"  states sent        {sum(sent.values())}  (x{n - 1} receivers = {expected})")
    print(f"  delivery ratio     {100 * ratio:.3f} %  ({got}/{expected})   target >= 99.9 %")
    print(f"  latency p50        {np.percentile(lat, 50):.2f} ms")
    print(f"  latency p99        {np.percentile(lat, 99):.2f} ms   target < 20 ms")
    print(f"  latency max        {lat.max():.2f} ms")
    print(f"  CPU per agent      {100 * cpu / args.duration / n:.2f} % of a core "
          f"(workers {100 * cpu / args.duration:.0f} % total)")
    if router is not None:
        print(f"  router CPU         {100 * (rcpu1 - rcpu0) / args.duration:.1f} % of a core")
    print(f"  rejected           {rejected}")
    print(f"  verdict            {'PASS' if ok else 'BELOW TARGET'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
