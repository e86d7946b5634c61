"""Replay, staleness and clock checks, and the receiver that counts what it refuses.

Pure: no sockets and no clock of its own; ``now_ms`` (UNIX milliseconds, the receiver's
clock -- its autopilot's time in flight) is always an argument, so the rules are tested
without IO and shared by the onboard peer link and the GCS. Without ``clocks`` every sender
is taken to be on the receiver's clock; with them (:class:`ClockConfig`) each sender's offset
is estimated from its states and its messages are judged on its own clock: two autopilots'
clocks are easily seconds apart (SITL instances under load, a GPS without the time yet).

Ordering rule. Per sender and per message type (a "stream"), a message is accepted only if
its ``(time_ms, seq)`` is strictly greater, lexicographically, than that of the last one
accepted. Why not ``seq`` alone: a daemon that restarts counts from 0 again, and would then
be refused as a replay forever; its clock, however, has moved on. Any captured message
replayed later is refused: either as ``replay`` (not newer than the last accepted) or as
``stale`` (older than the window), whichever check it fails first. ``seq`` breaks ties within
one millisecond and lets receivers count losses.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

from .errors import REASONS, CodecError
from .messages import Ack, AgentState, Event, Message, MsgType, OperatorCommand, Status, decode
from .signing import KeyLike, as_signer


@dataclass(frozen=True)
class FreshnessConfig:
    """Limits of the timestamp window, in milliseconds."""

    stale_ms: int = 1000  # docs/design.md: membership/staleness timeout about 1 s
    future_ms: int = 500  # tolerated clock skew between two autopilots' clocks


@dataclass(frozen=True)
class ClockConfig:
    """Per-sender clock offsets (milliseconds of the receiver's clock unless said otherwise).

    ``max_offset_ms``: a sender whose stamps are further than this from our clock is refused
    (whatever its delay could be, we cannot tell an offset from an age beyond it).
    ``warn_offset_ms``: an offset worth a warning. ``window_ms``: the envelope's window.
    ``max_slew``: how fast (ms per ms) the estimate may fall: above the rate difference of two
    clocks (1 % is a poor crystal; a CPU-starved SITL lags by a few %), and the most an
    on-path attacker who delays every state can hide of that delay. ``resync_ms``: a sender
    whose every newer state is refused as stale or future for this long has had its clock (or
    ours) jump: the estimate restarts from its states. ``warmup_states``: the warm-up lasts
    this many states, or ``window_ms``, whichever is longer (our clock may jump meanwhile).
    """

    max_offset_ms: int = 10_000
    warn_offset_ms: int = 1_000
    window_ms: int = 2_000
    max_slew: float = 0.05
    resync_ms: int = 3_000
    warmup_states: int = 20

    def __post_init__(self) -> None:
        if not (0 < self.warn_offset_ms <= self.max_offset_ms and self.window_ms > 0
                and self.max_slew >= 0 and self.resync_ms > 0):  # fmt: skip
            raise ValueError(f"inconsistent clock limits: {self}")


class ClockOffset:
    """One sender's clock offset: the upper envelope of ``x = stamp - now`` at receipt.

    Transport only ever delays a state, so ``x = offset - delay`` and the least delayed state
    of a window is the best witness of the offset; the envelope (a windowed maximum, i.e. the
    windowed minimum of the apparent delay) follows it. The estimate rises to the envelope at
    once (no authentic stamp can be ahead of its sender's clock, so a higher ``x`` is a better
    witness, never a forgery) and falls at most ``max_slew`` ms per ms (a sender's clock slower
    than ours; an envelope outlier leaving the window). The age of a state is then
    ``now - (stamp - offset)``: its delay beyond the best delay seen.

    Pure: ``x`` and ``now`` are arguments. Fed only by :class:`Freshness` with states it
    accepted (authenticated, newer than the last accepted of the sender, within the window).
    """

    def __init__(self, config: ClockConfig, x: float, now: float, *, started: float | None = None,
                 n: int = 0) -> None:
        self.config = config
        self.n = n  # states taken (warm-up: see Freshness)
        self.offset = float(x)
        self.started = now if started is None else started  # our clock at the first state (warm-up)
        self._t = now
        self._win: deque[tuple[float, float]] = deque([(now, float(x))])  # (now, x), x decreasing

    def age(self, x: float) -> float:
        """Age (ms) of a state whose ``stamp - now`` is ``x``: ``offset - x``."""
        return self.offset - x

    def shift(self, delta: float) -> None:
        """Add ``delta`` to the offset and to every witness of the window."""
        self.offset += delta
        self._win = deque((t, x + delta) for t, x in self._win)

    def update(self, x: float, now: float) -> None:
        """Take one accepted state's ``x`` received at ``now``."""
        self.n += 1
        win = self._win
        while win and win[-1][1] <= x:
            win.pop()  # never the maximum again while this newer one is in the window
        win.append((now, float(x)))
        while now - win[0][0] > self.config.window_ms:
            win.popleft()  # the newest stays: its time is ``now``
        env = win[0][1]
        dt = max(0.0, now - self._t)
        self.offset = env if env >= self.offset else max(env, self.offset - self.config.max_slew * dt)
        self._t = now


class Freshness:
    """Per-stream last ``(time_ms, seq)`` and the timestamp window.

    With ``clocks`` (the onboard peer link, the ground station), each sender's clock offset
    is estimated from its ``learn`` messages (states, 10 Hz) and every message of that sender
    is judged on the sender's clock brought to ours (:class:`ClockOffset`): a peer whose
    autopilot clock is seconds off, or runs at another rate, is accepted with its true age.
    Rules, per sender:

    * ``|stamp - now| > max_offset_ms``: refused (``future`` or ``stale``), counted in
      :meth:`clock_refusals` unless it is not newer than the last accepted (a replay); the
      estimate is never touched.
    * first state: the estimate starts at its ``x``. For ``window_ms`` after that (warm-up) a
      state ahead of the estimate raises it whatever the step (the warm-up also lasts
      ``warmup_states`` states: our own clock may jump while it starts), so a first state that was a
      replay (or just late) is corrected by the next genuine one; a newer state far behind it
      restarts the estimate there (a daemon catching up on a backlog at start-up: its clock,
      or ours, was behind).
    * then: age ``> stale_ms`` -> ``stale``, age ``< -future_ms`` -> ``future``, as without
      clocks but on the sender's clock; neither moves the estimate. If *every* state of the
      sender newer than its last accepted one is refused so for ``resync_ms``, one of the
      clocks jumped (a GPS got its time, a SITL restarted): the estimate restarts there.
    * the ``(time, seq)`` ordering rule as without clocks; only accepted states update the
      estimate, so a replay (never newer) cannot drag it.

    Messages of a sender without an estimate (operators' commands, a ground station's first
    statuses) are judged against every known clock: accepted if within the window of ours or
    of any sender's (the operator stamps in the clock of one of the agents).
    """

    def __init__(
        self,
        config: FreshnessConfig | None = None,
        *,
        clocks: ClockConfig | None = None,
        learn: Iterable[int] = (MsgType.STATE,),
    ) -> None:
        self.config = config or FreshnessConfig()
        self.clocks = clocks
        self._learn = frozenset(int(t) for t in learn)
        self._last: dict[tuple[int, int], tuple[int, int]] = {}
        self._offsets: dict[int, ClockOffset] = {}
        self._bad_since: dict[int, float] = {}  # sender -> our clock at its first refusal since an accept
        self._clock_refused: dict[int, tuple[int, float]] = {}  # sender -> (count, last stamp - now)
        self.resyncs = 0

    def check(self, stream: tuple[int, int], seq: int, time_ms: int, now_ms: int) -> None:
        """Accept (and remember) or raise :class:`CodecError` ``future``/``stale``/``replay``.

        ``stream`` is ``(message type, sender)``. Only accepted messages move the stream's
        high-water mark, so a refused message can never lock a sender out.
        """
        mark = (time_ms, seq)
        last = self._last.get(stream)
        newer = last is None or mark > last
        if self.clocks is None:
            lo, hi = 0.0, 0.0
            self._window(time_ms - now_ms, lo, hi)
        elif stream[0] in self._learn:
            self._check_learnt(stream[1], time_ms - now_ms, now_ms, newer)
        else:
            est = self._offsets.get(stream[1])
            if est is not None:
                lo = hi = est.offset
            else:
                known = [e.offset for e in self._offsets.values()]
                lo, hi = min([0.0, *known]), max([0.0, *known])
            self._window(time_ms - now_ms, lo, hi)
        if not newer:
            raise CodecError("replay", f"(time, seq) {mark} not after {last}")
        self._last[stream] = mark
        if self.clocks is not None and stream[0] in self._learn:
            self._bad_since.pop(stream[1], None)
            est = self._offsets.get(stream[1])
            if est is None:
                self._offsets[stream[1]] = ClockOffset(self.clocks, time_ms - now_ms, now_ms)
            else:
                est.update(time_ms - now_ms, now_ms)

    def _window(self, x: float, lo: float, hi: float) -> None:
        """Refuse ``x = stamp - now`` outside ``[lo - stale, hi + future]``."""
        if x - hi > self.config.future_ms:
            raise CodecError("future", f"{x - hi:.0f} ms ahead")
        if lo - x > self.config.stale_ms:
            raise CodecError("stale", f"{lo - x:.0f} ms old")

    def _check_learnt(self, sender: int, x: int, now_ms: int, newer: bool) -> None:
        cfg = self.clocks
        assert cfg is not None
        if abs(x) > cfg.max_offset_ms:
            if newer:  # a replay (never newer) says nothing of the sender's clock
                n, _ = self._clock_refused.get(sender, (0, 0.0))
                self._clock_refused[sender] = (n + 1, float(x))
            raise CodecError("future" if x > 0 else "stale",
                             f"clock offset {x / 1000:+.1f} s beyond {cfg.max_offset_ms / 1000:g} s")  # fmt: skip
        est = self._offsets.get(sender)
        if est is None:
            return
        age = est.age(x)
        warm = est.n < cfg.warmup_states or now_ms - est.started <= cfg.window_ms
        if age <= self.config.stale_ms and (age >= -self.config.future_ms or warm):
            return
        if warm and newer:
            # Still learning: one of the first states was fresher than the rest will be (ours
            # or its daemon was catching up on a backlog at start-up). Start over from this one.
            self._offsets[sender] = ClockOffset(cfg, x, now_ms, started=est.started, n=est.n)
            return
        if newer:
            since = self._bad_since.setdefault(sender, now_ms)
            if now_ms - since >= cfg.resync_ms:
                # Every newer state refused for resync_ms: a clock jumped. Start over from here.
                del self._offsets[sender]
                self.resyncs += 1
                return
        if age > self.config.stale_ms:
            raise CodecError("stale", f"{age:.0f} ms old on its clock (offset {est.offset:.0f} ms)")
        raise CodecError("future", f"{-age:.0f} ms ahead on its clock (offset {est.offset:.0f} ms)")

    def offset_ms(self, sender: int) -> float | None:
        """``sender``'s clock minus ours, ms, as estimated (None: no state accepted yet)."""
        est = self._offsets.get(sender)
        return None if est is None else est.offset

    def offsets(self) -> dict[int, float]:
        """Every sender's estimated offset, ms."""
        return {s: e.offset for s, e in self._offsets.items()}

    def clock_refusals(self) -> dict[int, tuple[int, float]]:
        """Per sender refused for its offset: (count, last ``stamp - now`` in ms)."""
        return dict(self._clock_refused)

    def shift_offsets(self, delta_ms: float) -> None:
        """Our clock moved ``delta_ms`` ahead (a ground station now follows another agent's
        clock): every sender's offset is that much smaller. Marks are the senders' own."""
        for est in self._offsets.values():
            est.shift(-delta_ms)

    def reset_clocks(self) -> None:
        """Forget every offset estimate and clock refusal (our clock changed beyond recognition:
        a ground station now follows another agent's). Marks stay: replays are still refused."""
        self._offsets.clear()
        self._bad_since.clear()
        self._clock_refused.clear()

    def forget(self, sender: int) -> None:
        """Drop every stream and the clock estimate of ``sender`` (e.g. after it left)."""
        for stream in [s for s in self._last if s[1] == sender]:
            del self._last[stream]
        self._offsets.pop(sender, None)
        self._bad_since.pop(sender, None)


class Receiver:
    """decode + team filter + freshness, counting every refusal under its reason.

    ``team``: sysids whose states/acks/events are accepted (None: any authenticated sender).
    ``operators``: senders whose commands are accepted (None: any authenticated sender).
    ``clocks``: estimate each sender's clock offset (see :class:`Freshness`); None: every
    sender is on the receiver's clock.
    Not thread-safe by itself; the peer link calls it under its lock.
    """

    def __init__(
        self,
        key: KeyLike,
        *,
        team: Iterable[int] | None = None,
        operators: Iterable[int] | None = None,
        freshness: FreshnessConfig | None = None,
        clocks: ClockConfig | None = None,
    ) -> None:
        self._signer = as_signer(key)
        self.team: frozenset[int] | None = None if team is None else frozenset(team)
        self.operators: frozenset[int] | None = None if operators is None else frozenset(operators)
        self.freshness = Freshness(freshness, clocks=clocks)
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
