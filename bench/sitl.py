"""How many stub vehicles one process keeps at 1x real time, each with a connected client
receiving 10 Hz GLOBAL_POSITION_INT, and the CPU the vehicle process uses.

Runs ``vl-sitl vehicles -n N --speedup 1`` as a subprocess for growing N; this process is
the clients (one TCP connection per vehicle, real MAVLink parsing with pymavlink). A size
passes when every vehicle delivered >= 95 % of its 10 Hz position stream, the simulated
clock (SYSTEM_TIME) kept within 2 % of the wall clock, and the vehicle process used less
than one core. Prints one line per N and the largest N that passed.

    python bench/sitl.py [--sizes 10,25,50,75,100] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import selectors
import socket
import subprocess
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mav


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc (Linux)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_base(n: int) -> int:
    for base in range(30000, 60000 - 10 * n, 1000):
        try:
            socks = []
            for i in range(n):
                s = socket.socket()
                s.bind(("127.0.0.1", base + 10 * i))
                socks.append(s)
            for s in socks:
                s.close()
            return base
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no free ports")


def run_size(n: int, seconds: float) -> dict:
    base = free_base(n)
    proc = subprocess.Popen([sys.executable, "-c", "from sitl.cli import run; run()",
                             "vehicles", "-n", str(n), "--speedup", "1", "--settle", "0",
                             "--base-port", str(base)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        proc.stdout.readline()  # the ports are open
        sel = selectors.DefaultSelector()
        parsers = {}
        for i in range(n):
            s = socket.create_connection(("127.0.0.1", base + 10 * i))
            s.setblocking(False)
            p = mav.MAVLink(None, srcSystem=255, srcComponent=190)
            p.robust_parsing = True
            s.sendall(mav.MAVLink_command_long_message(
                i + 1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 100_000, 0, 0, 0, 0, 0
            ).pack(p))
            parsers[s] = (i + 1, p)
            sel.register(s, selectors.EVENT_READ)
        counts = dict.fromkeys(range(1, n + 1), 0)
        first_st = last_st = None
        warm = time.monotonic() + 2.0  # let the streams reach their rate
        t_end = warm + seconds
        cpu0 = None
        while time.monotonic() < t_end:
            now = time.monotonic()
            if cpu0 is None and now >= warm:
                cpu0, w0 = cpu_seconds(proc.pid), now
            for key, _ in sel.select(0.05):
                sysid, p = parsers[key.fileobj]
                data = key.fileobj.recv(65536)
                for m in p.parse_buffer(data) or []:
                    if cpu0 is None:
                        continue
                    t = m.get_type()
                    if t == "GLOBAL_POSITION_INT":
                        counts[sysid] += 1
                    elif t == "SYSTEM_TIME" and sysid == 1:
                        pair = (time.monotonic(), m.time_boot_ms / 1000.0)
                        first_st = first_st or pair
                        last_st = pair
        wall = time.monotonic() - w0
        cpu = (cpu_seconds(proc.pid) - cpu0) / wall
        rates = [c / wall for c in counts.values()]
        ratio = ((last_st[1] - first_st[1]) / (last_st[0] - first_st[0])
                 if first_st and last_st and last_st[0] > first_st[0] else float("nan"))
        for key in list(sel.get_map().values()):
            key.fileobj.close()
        ok = min(rates) >= 9.5 and abs(ratio - 1.0) <= 0.02 and cpu < 1.0
        return {"n": n, "min_hz": min(rates), "mean_hz": sum(rates) / n, "clock": ratio,
                "cpu": cpu, "ok": ok}
    finally:
        proc.terminate()
        proc.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10,25,50,75,100")
    ap.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args()
    best = 0
    for n in (int(x) for x in a.sizes.split(",")):
        r = run_size(n, a.seconds)
        print(f"n={r['n']:4d}  position stream min {r['min_hz']:5.2f} Hz  mean {r['mean_hz']:5.2f}"
              f" Hz  sim/wall {r['clock']:.3f}  vehicle-process CPU {100 * r['cpu']:5.1f} %"
              f"  {'ok' if r['ok'] else 'FALLS BEHIND'}", flush=True)
        if r["ok"]:
            best = max(best, n)
    print(f"largest N kept at 1x with 10 Hz positions to a client each: {best} "
          f"(target 50, one core)")


if __name__ == "__main__":
    main()
