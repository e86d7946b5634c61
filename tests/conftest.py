"""The fixtures shared by the tests: in-process stub swarms and pymavlink clients, closed at the end.

The helpers they are built on (and that test modules import) are in tests/support.py.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from support import SPEEDUP, Gcs, free_base_port

from sitl.mavlink_server import Swarm, SwarmThread


@pytest.fixture
def swarm_factory() -> Iterator[Callable[..., SwarmThread]]:
    """Start in-process swarms on free ports; all are stopped at the end of the test."""
    started: list[SwarmThread] = []

    def make(n: int = 1, speedup: float = SPEEDUP, **kw) -> SwarmThread:
        kw.setdefault("settle_s", 5.0)
        kw.setdefault("arm_delay_s", 5.0)  # ArduPlane's 13.6 s more is not what these tests test
        base = free_base_port(n)
        h = SwarmThread(Swarm(n, base_port=base, speedup=speedup, **kw)).start()
        started.append(h)
        return h

    yield make
    for h in started:
        h.stop()


@pytest.fixture
def gcs_factory() -> Iterator[Callable[..., Gcs]]:
    """pymavlink clients, closed at the end of the test."""
    made: list[Gcs] = []

    def make(port: int, **kw) -> Gcs:
        g = Gcs(port, **kw)
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()
