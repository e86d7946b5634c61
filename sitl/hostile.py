"""A hostile peer on the swarm's Zenoh: garbage, forged and replayed messages, a forged `go`.

What a daemon must survive on a shared network: every payload here is either malformed,
signed with the wrong key, or a replay of a genuine one. The demo runs it with ``--hostile``
and the report's ``rejected`` counts what the agents refused.
"""

from __future__ import annotations

import contextlib
import os
import struct
import threading
import time
from collections import deque
from typing import Any

from protocol import keyspace
from protocol.messages import AgentState, CommandCode, OperatorCommand
from protocol.shared.zenoh_session import undeclare_all


class HostilePeer:
    """Sends, every ``period`` s of wall time, one of each attack; a context manager (a thread)."""

    def __init__(self, session: Any, swarm: str, sysids: list[int], period: float = 0.2, replay_delay: float = 2.0,
                 seed: int = 0) -> None:
        self.session = session
        self.swarm = swarm
        self.sysids = sysids
        self.period = period
        self.replay_delay = replay_delay
        self.sent: dict[str, int] = {"garbage": 0, "forged_state": 0, "replayed": 0, "forged_go": 0}
        self._captured: deque[tuple[float, str, bytes]] = deque(maxlen=2000)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hostile", daemon=True)
        self._wrong_key = os.urandom(32)
        self._entities: list[Any] = []
        self._seq = 0
        self._i = 0

    def __enter__(self) -> HostilePeer:
        import zenoh

        s = self.session
        remote = zenoh.Locality.REMOTE  # genuine traffic only, not our own forgeries
        self._entities = [
            s.declare_subscriber(keyspace.state_all(self.swarm), self._capture, allowed_origin=remote),
            s.declare_subscriber(keyspace.cmd_key(self.swarm), self._capture, allowed_origin=remote),
        ]
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        undeclare_all(self._entities)

    def _capture(self, sample: Any) -> None:
        with contextlib.suppress(Exception), self._lock:  # never let a callback raise on Zenoh's thread
            self._captured.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def _newest_time_ms(self) -> int:
        """The swarm's current time, read off the newest captured state (no key needed).

        Forged messages carry a plausible, current timestamp: only the tag can give them away.
        """
        with self._lock:
            captured = list(self._captured)
        for _, key, data in reversed(captured):
            if "/state/" in key and len(data) >= 16:
                return struct.unpack_from("<Q", data, 8)[0]  # after ver, type, sysid, phase, seq
        return round(time.time() * 1000)

    def _run(self) -> None:
        put = self.session.put
        while not self._stop.wait(self.period):
            self._i += 1
            self._seq += 1
            k = self.sysids[self._i % len(self.sysids)]
            t_ms = self._newest_time_ms()
            try:
                put(keyspace.state_key(self.swarm, k), os.urandom(1 + self._i % 80))
                self.sent["garbage"] += 1
                forged = AgentState(k, self._seq + 10**6, t_ms, 435_637_000, 14_800_000, 250_000, 0, 0, 0, 4,
                                    epoch=9, command=CommandCode.GO)
                put(keyspace.state_key(self.swarm, k), forged.encode(self._wrong_key))
                self.sent["forged_state"] += 1
                now = time.monotonic()
                with self._lock:
                    old = [(key, d) for (tc, key, d) in self._captured if now - tc >= self.replay_delay]
                if old:
                    key, data = old[self._i % len(old)]
                    put(key, data)
                    self.sent["replayed"] += 1
                if self._i % 5 == 0:
                    go = OperatorCommand(255, CommandCode.GO, 999, self._seq, t_ms)
                    put(keyspace.cmd_key(self.swarm), go.encode(self._wrong_key))
                    self.sent["forged_go"] += 1
            except Exception:  # the session closed under us at shutdown
                return
