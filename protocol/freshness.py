"""Replay, staleness and clock checks, and the receiver that counts what it refuses.

Pure: no sockets and no clock of its own; ``now_ms`` (UNIX milliseconds, on the same clock
as the senders' timestamps -- the autopilots' GPS-disciplined time in flight) is always an
argument, so the rules are tested without IO and shared by the onboard peer link and the GCS.

Ordering rule. Per sender and per message type (a "stream"), a message is accepted only if
its ``(time_ms, seq)`` is strictly greater, lexicographically, than that of the last one
accepted. Why not ``seq`` alone: a daemon that restarts counts from 0 again, and would then
be refused as a replay forever; its clock, however, has moved on. Any captured message
replayed later is refused: either as ``replay`` (not newer than the last accepted) or as
``stale`` (older than the window), whichever check it fails first. ``seq`` breaks ties within
one millisecond and lets receivers count losses.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from .errors import REASONS, CodecError
from .messages import Ack, AgentState, Event, Message, MsgType, OperatorCommand, Status, decode
from .signing import KeyLike, as_signer


@dataclass(frozen=True)
class FreshnessConfig:
    """Limits of the timestamp window, in milliseconds."""

    stale_ms: int = 1000  # DESIGN.md: membership/staleness timeout about 1 s
    future_ms: int = 500  # tolerated clock skew between two autopilots' clocks


class Freshness:
    """Per-stream last ``(time_ms, seq)`` and the timestamp window."""

    def __init__(self, config: FreshnessConfig | None = None) -> None:
        self.config = config or FreshnessConfig()
        self._last: dict[tuple[int, int], tuple[int, int]] = {}

    def check(self, stream: tuple[int, int], seq: int, time_ms: int, now_ms: int) -> None:
        """Accept (and remember) or raise :class:`CodecError` ``future``/``stale``/``replay``.

        ``stream`` is ``(message type, sender)``. Only accepted messages move the stream's
        high-water mark, so a refused message can never lock a sender out.
        """
        if time_ms - now_ms > self.config.future_ms:
            raise CodecError("future", f"{time_ms - now_ms} ms ahead")
        if now_ms - time_ms > self.config.stale_ms:
            raise CodecError("stale", f"{now_ms - time_ms} ms old")
        mark = (time_ms, seq)
        last = self._last.get(stream)
        if last is not None and mark <= last:
            raise CodecError("replay", f"(time, seq) {mark} not after {last}")
        self._last[stream] = mark

    def forget(self, sender: int) -> None:
        """Drop every stream of ``sender`` (e.g. after it left)."""
        for stream in [s for s in self._last if s[1] == sender]:
            del self._last[stream]


class Receiver:
    """decode + team filter + freshness, counting every refusal under its reason.

    ``team``: sysids whose states/acks/events are accepted (None: any authenticated sender).
    ``operators``: senders whose commands are accepted (None: any authenticated sender).
    Not thread-safe by itself; the peer link calls it under its lock.
    """

    def __init__(
        self,
        key: KeyLike,
        *,
        team: Iterable[int] | None = None,
        operators: Iterable[int] | None = None,
        freshness: FreshnessConfig | None = None,
    ) -> None:
        self._signer = as_signer(key)
        self.team: frozenset[int] | None = None if team is None else frozenset(team)
        self.operators: frozenset[int] | None = None if operators is None else frozenset(operators)
        self.freshness = Freshness(freshness)
        self._rejected = dict.fromkeys(REASONS, 0)
        self.accepted = 0

    def accept(self, data: bytes, now_ms: int) -> Message:
        """The message in ``data`` if it passes every check; else count and raise CodecError."""
        try:
            msg = decode(data, self._signer)
            self._check_sender(msg)
            self.freshness.check((_type_of(msg), msg.sender), msg.seq, msg.time_ms, now_ms)
        except CodecError as e:
            self._rejected[e.reason] += 1
            raise
        self.accepted += 1
        return msg

    def _check_sender(self, msg: Message) -> None:
        allowed = self.operators if isinstance(msg, OperatorCommand) else self.team
        if allowed is not None and msg.sender not in allowed:
            raise CodecError("foreign", f"sender {msg.sender} not in {sorted(allowed)}")

    def count(self, reason: str) -> None:
        """Count a refusal decided outside :meth:`accept` (e.g. a key/sysid mismatch)."""
        if reason not in self._rejected:
            raise ValueError(f"unknown reason {reason!r}")
        self._rejected[reason] += 1

    def rejected(self) -> dict[str, int]:
        """A copy of the refusal counters, one key per reason of :data:`REASONS`."""
        return dict(self._rejected)


_TYPES: dict[type, int] = {
    AgentState: MsgType.STATE,
    OperatorCommand: MsgType.COMMAND,
    Ack: MsgType.ACK,
    Event: MsgType.EVENT,
    Status: MsgType.STATUS,
}


def _type_of(msg: Message) -> int:
    return _TYPES[type(msg)]
