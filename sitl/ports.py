"""Free TCP ports on loopback, for tests and benchmarks that start vehicles and daemons.

The stub's vehicle i listens on base + 10·i (ArduPilot SITL's convention), so a caller may
need a whole block of ports at a given spacing, not just one.
"""

from __future__ import annotations

import socket


def free_ports(k: int, step: int = 1, host: str = "127.0.0.1", tries: int = 200) -> list[int]:
    """``k`` ports ``base + step·i`` that could all be bound just now (RuntimeError if none)."""
    for _ in range(tries):
        with socket.socket() as s:
            s.bind((host, 0))
            base = s.getsockname()[1]
        ports = [base + step * i for i in range(k)]
        if ports[-1] > 65000:
            continue
        socks: list[socket.socket] = []
        try:
            for p in ports:
                t = socket.socket()
                socks.append(t)
                t.bind((host, p))
            return ports
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError(f"no block of {k} free ports {step} apart on {host}")
