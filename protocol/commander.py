"""The operator side of commands: send ``go``/``abort`` with a fresh epoch, collect acks.

Used by the GCS (``vl-gcs go``/``abort``) and by tests; lives in :mod:`protocol` because the
GCS may import only this package. It needs an open Zenoh session (see
:func:`protocol.shared.zenoh_session.open_session`), which it does not close.

A fresh epoch is one larger than every epoch seen: in the agents' states (the commander
listens to them first, briefly) and in the commander's own previous commands. The command is
re-sent (same epoch, new sequence number and timestamp, so receivers' replay checks pass)
until every target acked or the timeout expired; agents treat a resend of the epoch they are
in as a duplicate.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final

from protocol.shared.zenoh_session import undeclare_all

from . import keyspace
from .epochs import fresh_epoch
from .errors import CodecError
from .freshness import ClockConfig, FreshnessConfig, Receiver
from .messages import Ack, AckResult, AgentState, CommandCode, OperatorCommand
from .signing import KeyLike, as_signer

DEFAULT_OPERATOR_ID: Final[int] = 255  # MAVLink's customary GCS system id
MAX_EPOCH: Final[int] = 0xFFFF


@dataclass(frozen=True)
class CommandResult:
    """Outcome of :meth:`Commander.send`."""

    code: CommandCode
    epoch: int
    acks: dict[int, Ack] = field(default_factory=dict)
    missing: frozenset[int] = frozenset()

    @property
    def ok(self) -> bool:
        """Every target acked, and every ack is ACCEPTED."""
        return not self.missing and all(a.result == AckResult.ACCEPTED for a in self.acks.values())


class Commander:
    """Sends operator commands on ``vlswarm/<swarm>/cmd`` and waits for acks. A context manager.

    ``clock``: UNIX seconds for the commands' timestamps and the receivers' freshness checks.
    """

    def __init__(
        self,
        session: Any,
        swarm: str,
        key: KeyLike,
        *,
        sender: int = DEFAULT_OPERATOR_ID,
        clock: Callable[[], float] = time.time,
        freshness: FreshnessConfig | None = None,
    ) -> None:
        self.swarm = keyspace.check_swarm(swarm)
        if not 1 <= sender <= 255:
            raise ValueError("sender must be in 1..255")
        self.sender = sender
        self._session = session
        self._signer = as_signer(key)
        self._clock = clock
        # The agents' clocks differ: acks are judged on each one's; a caller who widened the
        # window (to take whatever it hears) must not be narrowed by the offset limit.
        fc = freshness or FreshnessConfig()
        limit = max(ClockConfig.max_offset_ms, fc.stale_ms, fc.future_ms)
        self._rx = Receiver(self._signer, freshness=freshness, clocks=ClockConfig(max_offset_ms=limit))
        self._cond = threading.Condition()
        self._states: dict[int, AgentState] = {}
        self._acks: dict[int, Ack] = {}
        self._epoch_seen = 0
        self._last_epoch = 0
        self._waiting_epoch = -1
        self._seq = 0
        self._entities: list[Any] = []

    def __enter__(self) -> Commander:
        import zenoh

        s = self._session
        self._pub = s.declare_publisher(
            keyspace.cmd_key(self.swarm),
            congestion_control=zenoh.CongestionControl.BLOCK,  # the operator may wait; a drop not
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._entities = [
            self._pub,
            s.declare_subscriber(keyspace.ack_all(self.swarm), self._on_sample),
            s.declare_subscriber(keyspace.state_all(self.swarm), self._on_sample),
        ]
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        undeclare_all(self._entities)

    def _on_sample(self, sample: Any) -> None:
        try:
            data = sample.payload.to_bytes()
        except Exception:
            return
        with self._cond:
            try:
                msg = self._rx.accept(data, round(self._clock() * 1000))
            except CodecError:
                return  # counted in rejected()
            if isinstance(msg, AgentState):
                self._states[msg.sysid] = msg
                self._epoch_seen = max(self._epoch_seen, msg.epoch)
            elif isinstance(msg, Ack):
                self._epoch_seen = max(self._epoch_seen, msg.agent_epoch)
                if msg.cmd_sender == self.sender and msg.epoch == self._waiting_epoch:
                    self._acks[msg.sysid] = msg
            self._cond.notify_all()

    def states(self) -> dict[int, AgentState]:
        """The last authenticated state heard from each agent."""
        with self._cond:
            return dict(self._states)

    def current_epoch(self) -> int:
        """The highest epoch seen in states and acks, or sent by this commander."""
        with self._cond:
            return max(self._epoch_seen, self._last_epoch)

    def rejected(self) -> dict[str, int]:
        """Refusal counters of what this commander received."""
        with self._cond:
            return self._rx.rejected()

    def send(
        self,
        code: CommandCode,
        targets: Iterable[int],
        *,
        timeout: float = 5.0,
        epoch: int | None = None,
        target: int = 0,
        param: int = 0,
        resend_s: float = 0.3,
        learn_s: float = 1.0,
    ) -> CommandResult:
        """Send ``code`` and wait until every sysid in ``targets`` acked it, or ``timeout`` (s).

        ``epoch`` None: learn the agents' epochs for up to ``learn_s`` (until a state of every
        target was heard) and use the highest seen plus one. ``target`` 0 addresses everyone.
        """
        if not self._entities:
            raise RuntimeError("use the Commander as a context manager: `with Commander(...) as c`")
        want = frozenset(targets)
        t0 = time.monotonic()
        if epoch is None:
            with self._cond:
                self._cond.wait_for(lambda: want <= self._states.keys(), timeout=learn_s)
                epoch = fresh_epoch(self._epoch_seen, self._last_epoch)
        if not 1 <= epoch <= MAX_EPOCH:
            raise ValueError(f"epoch {epoch} outside 1..{MAX_EPOCH}")
        with self._cond:
            self._last_epoch = max(self._last_epoch, epoch)
            self._waiting_epoch = epoch
            self._acks = {}
        deadline = t0 + timeout
        while True:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            cmd = OperatorCommand(
                sender=self.sender, code=CommandCode(code), epoch=epoch, seq=self._seq,
                time_ms=round(self._clock() * 1000), target=target, param=param,
            )  # fmt: skip
            self._pub.put(cmd.encode(self._signer))
            with self._cond:
                until = min(deadline, time.monotonic() + resend_s)
                self._cond.wait_for(
                    lambda: want <= self._acks.keys(), timeout=max(0.0, until - time.monotonic())
                )
                done = want <= self._acks.keys()
                acks = dict(self._acks)
            if done or time.monotonic() >= deadline:
                break
        with self._cond:
            self._waiting_epoch = -1
        return CommandResult(CommandCode(code), epoch, acks, want - acks.keys())
