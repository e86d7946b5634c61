"""The peer link: the onboard Zenoh adapter between the daemon and the rest of the swarm.

What it does:

* publishes the agent's signed state (:meth:`PeerLink.publish_state`, called by the daemon at
  each 10 Hz tick) on ``vlswarm/<swarm>/state/<sysid>``;
* follows the team's states and keeps each peer's last one, with its age
  (:meth:`PeerLink.view`);
* declares a liveliness token ``.../alive/<sysid>`` and follows the others' (join and leave
  events, :meth:`PeerLink.take_membership_events`: hints for the log, never membership);
* drops and counts, per reason, what fails to decode, fails its tag, is replayed, stale, from
  the future or from a sysid outside the team (:meth:`PeerLink.counters`), logging at most one
  line per reason every 5 s (:class:`protocol.ratelimit.LogLimiter`);
* receives operator commands on ``.../cmd``, acks them on ``.../ack/<sysid>`` and tracks the
  highest authenticated command epoch seen -- from the operator or from a peer's state -- so
  an agent that missed a command follows its peers (:meth:`PeerLink.epoch_info`).

Threading: Zenoh calls the callbacks on its own threads. They only decode, check and store
under one lock; nothing they do can block for long or raise. The daemon's thread does all
sending (states, acks, events), so a slow network never stalls a callback and a stalled
daemon stops acking -- which is the truth about it.

Trust: states and commands are authenticated (HMAC under the swarm key). Liveliness tokens
are not (Zenoh carries them without our tag, and anyone on the network can declare or drop
``alive/2``): they are a hint shown in :meth:`PeerLink.members`, and decide nothing. A peer is
in :meth:`PeerLink.view` through a fresh authenticated state and leaves it only when its last
state goes stale; a token's leave once dropped the peer at once, and a keyless peer toggling
``alive/2`` at 50 Hz made the team lose member 2 on most ticks.

Hostile input is refused as cheaply as possible, in this order, each step counted: the
payload's length as Zenoh reports it (one size per key, :func:`protocol.messages.size_of`:
an oversize payload is never copied out of Zenoh), the key (strict ASCII sysid,
:func:`protocol.keyspace.try_sysid_of`), the header bytes against the key, and only then the
HMAC. With a team, the link subscribes to its members' state keys only, so states on any other
key are not even sent to us.
"""

from __future__ import annotations

import dataclasses
import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final

from protocol import keyspace
from protocol.epochs import supersedes
from protocol.errors import REASONS, TELEMETRY, CodecError, LinkError
from protocol.flags import Flag
from protocol.freshness import ClockConfig, FreshnessConfig, Receiver
from protocol.messages import (
    MAX_PHASE,
    Ack,
    AckResult,
    AgentState,
    CommandCode,
    Event,
    EventCode,
    MsgType,
    OperatorCommand,
    Status,
    decode,
    size_of,
)
from protocol.ratelimit import LogLimiter, suffix
from protocol.shared.zenoh_session import ZenohSettings, loopback_settings, open_session, undeclare_all
from protocol.signing import KeyLike, as_signer

log = logging.getLogger("vlswarm.peers")

_LOG_EVERY_S: Final[float] = 5.0  # rate limit of rejection warnings (and tracebacks), per reason
#: Puts per second accepted on each key we subscribe to from each peer session (Zenoh drops the
#: rest before Python): 5x a state stream at --speedup 10 (100 Hz), and what a keyless flood
#: on a member's key gets through to the HMAC. Unlimited, 12,000 forged states per second
#: reached each daemon and its loop fell from 9.5 to 5.7 ticks/s (bench/hostile.py, 3x).
MAX_RATE_HZ: Final[float] = 500.0
_STATE_SIZE: Final[int] = size_of(MsgType.STATE)
_COMMAND_SIZE: Final[int] = size_of(MsgType.COMMAND)
_MAX_QUEUED: Final[int] = 256  # bound on queued commands/acks/membership events
_CLOCK_WARN_EVERY_S: Final[float] = 30.0  # rate limit of clock warnings, per peer


@dataclass(frozen=True)
class PeerLinkConfig:
    """Settings of one agent's peer link.

    ``team``: the sysids allowed to speak as team members (None: any authenticated sysid).
    ``operators``: the sender ids whose commands are obeyed (None: any authenticated one).
    ``zenoh``: session settings (None: :func:`protocol.shared.zenoh_session.loopback_settings`).
    ``stale_s``: states older than this are refused and drop out of the view.
    ``future_s``: tolerated clock skew; states further ahead are refused as ``future``.
    ``max_clock_offset_s``: a peer whose clock is further than this from ours is refused
    (counted as ``future``/``stale`` and in ``clock_refused``, with a warning); within it each
    peer's offset is estimated and its states aged on its own clock
    (:class:`protocol.freshness.Freshness`). ``warn_clock_offset_s``: an offset worth a warning.
    ``auto_ack``: ack every authenticated command at the next :meth:`PeerLink.service`
    (ACCEPTED, or OUTDATED if its epoch is older than ours); False: a command that advances
    the epoch is acked only when the daemon calls :meth:`PeerLink.ack` (after its phase
    manager decided); resends of the current epoch and outdated ones are answered anyway.
    ``max_rate_hz``: puts per second Zenoh lets through from each peer session on each key we
    subscribe to (:data:`MAX_RATE_HZ`; None: no limit), when the link opens its own session.
    """

    swarm: str
    sysid: int
    team: frozenset[int] | None = None
    operators: frozenset[int] | None = None
    zenoh: ZenohSettings | None = None
    stale_s: float = 1.0
    future_s: float = 0.5
    auto_ack: bool = True
    max_clock_offset_s: float = 10.0
    warn_clock_offset_s: float = 1.0
    max_rate_hz: float | None = MAX_RATE_HZ

    def __post_init__(self) -> None:
        keyspace.check_swarm(self.swarm)
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid must be in 1..255, got {self.sysid}")
        if self.stale_s <= 0 or self.future_s < 0:
            raise ValueError("stale_s must be > 0 and future_s >= 0")
        if not 0 < self.warn_clock_offset_s <= self.max_clock_offset_s:
            raise ValueError("clock offsets: need 0 < warn_clock_offset_s <= max_clock_offset_s")


@dataclass(frozen=True)
class PeerEntry:
    """A peer as last heard: its state, the state's age (s) and whether its token is alive."""

    state: AgentState
    age: float
    alive: bool
    rx_time: float


@dataclass(frozen=True)
class EpochInfo:
    """The highest authenticated command epoch seen, and what set it.

    ``via`` is "operator" (the command itself reached us), "peer" (a peer's state carried a
    newer epoch: we missed the command) or "init" (epoch 0, nothing yet). ``source`` is the
    operator's sender id or the peer's sysid.
    """

    epoch: int = 0
    command: CommandCode = CommandCode.NONE
    source: int = 0
    via: str = "init"
    time: float = 0.0


@dataclass(frozen=True)
class MembershipEvent:
    """A liveliness token appeared ("join") or went away ("leave")."""

    kind: str
    sysid: int
    time: float


@dataclass
class _Pending:
    cmd: OperatorCommand
    result: AckResult
    agent_epoch: int = field(default=0)


class PeerLink:
    """One agent's Zenoh link to its team. Use as a context manager.

    ``clock`` returns UNIX seconds on the same clock as the states' timestamps (the
    autopilot's time in flight; ``time.time`` by default). ``session``: an already open Zenoh
    session to use (not closed by the link); None opens one from ``config.zenoh``.
    """

    def __init__(
        self,
        config: PeerLinkConfig,
        key: KeyLike,
        *,
        clock: Callable[[], float] = time.time,
        session: Any | None = None,
    ) -> None:
        self.config = config
        self._signer = as_signer(key)
        self._clock = clock
        self._lock = threading.Lock()
        self._rx = Receiver(
            self._signer,
            # Our own sysid is not a peer: a state on it is someone replaying ours (or a
            # confused key holder), refused as foreign before it could pass for a clock.
            team=None if config.team is None else config.team - {config.sysid},
            operators=config.operators,
            freshness=FreshnessConfig(
                stale_ms=round(config.stale_s * 1000), future_ms=round(config.future_s * 1000)
            ),
            clocks=ClockConfig(
                max_offset_ms=round(config.max_clock_offset_s * 1000),
                warn_offset_ms=round(config.warn_clock_offset_s * 1000),
            ),
        )
        self._extra = {
            "sent": 0, "send_errors": 0, "joins": 0, "leaves": 0,
            "commands": 0, "acks_sent": 0, "ignored": 0, "callback_errors": 0,
            "clock_warnings": 0, "bad_keys": 0, "oversize": 0,
        }  # fmt: skip
        self._clock_told: dict[int, tuple[float, int]] = {}  # sysid -> (monotonic time told, refusals then)
        self._peers: dict[int, tuple[AgentState, float]] = {}
        self._alive: set[int] = set()
        self._events: deque[MembershipEvent] = deque(maxlen=_MAX_QUEUED)
        self._commands: deque[OperatorCommand] = deque(maxlen=_MAX_QUEUED)
        self._pending_acks: deque[_Pending] = deque(maxlen=_MAX_QUEUED)
        self._epoch = EpochInfo()
        self._decision: tuple[int, AckResult] = (-1, AckResult.ACCEPTED)  # last ack(): epoch, result
        self._phase = 0
        # A random start (below _SEQ_START): two daemons started at the same instant on one
        # aircraft stamp their states with the same autopilot times, and counting alike from 0
        # each took the other's (seq, stamp) for its own echo, so that one of the pair never saw
        # its twin. The start stays far inside the twins' tie (TWIN_TIE_SEQ, 220).
        self._seq = secrets.randbelow(_SEQ_START)
        # Our states' recent seqs, and the authenticated, fresh states on our own sysid that we
        # never sent: another vl-onboard with our sysid (monotonic time seen, its seq).
        self._sent: dict[int, int] = {}  # seq -> time_ms of our recent states
        self._sent_order: deque[int] = deque()
        self._twins: deque[tuple[float, int, bool, int]] = deque(maxlen=_MAX_QUEUED)  # (wall, seq, holds, time_ms)
        self._logs = LogLimiter(_LOG_EVERY_S)
        self._given_session = session
        self._session: Any | None = None
        self._entities: list[Any] = []
        self._pub_state: Any | None = None
        self._pub_ack: Any | None = None
        self._pub_event: Any | None = None
        self._pub_status: Any | None = None

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> PeerLink:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> None:
        """Open the session (unless given one), declare publishers, subscribers and token."""
        import zenoh

        cfg = self.config
        if self._entities:
            raise LinkError("peer link already open")
        if self._given_session is not None:
            self._session = self._given_session
        else:
            team = cfg.team if cfg.team is not None else ()
            settings = cfg.zenoh or loopback_settings(cfg.sysid, team)
            keys = [keyspace.cmd_key(cfg.swarm)] + [keyspace.state_key(cfg.swarm, k) for k in sorted(team)]
            if cfg.max_rate_hz is not None:
                limits = tuple((k, cfg.max_rate_hz) for k in keys)
                settings = dataclasses.replace(settings, rate_limits=settings.rate_limits + limits)
            self._session = open_session(settings)
        s = self._session
        try:
            self._pub_state = s.declare_publisher(
                keyspace.state_key(cfg.swarm, cfg.sysid),
                congestion_control=zenoh.CongestionControl.DROP,  # never block the loop
                priority=zenoh.Priority.DATA_HIGH,
                express=False,  # let Zenoh batch (<= 1 ms): far fewer wakeups under fan-out
                reliability=zenoh.Reliability.BEST_EFFORT,  # docs/design.md; a newer one follows
            )
            self._pub_ack = s.declare_publisher(
                keyspace.ack_key(cfg.swarm, cfg.sysid),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._pub_event = s.declare_publisher(
                keyspace.event_key(cfg.swarm, cfg.sysid),
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._pub_status = s.declare_publisher(
                keyspace.status_key(cfg.swarm, cfg.sysid),
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.BEST_EFFORT,  # ~1 Hz; the next one replaces it
            )
            self._entities += [self._pub_state, self._pub_ack, self._pub_event, self._pub_status]
            remote = zenoh.Locality.REMOTE  # our own puts are not news
            # One subscriber per member: Zenoh then never routes to us a state on any other
            # key (``state/²``, ``state/999``: a flood on them costs us nothing). Our own key
            # too, remote only: states there are a twin's (another daemon with our sysid).
            selectors = ([keyspace.state_all(cfg.swarm)] if cfg.team is None else
                         [keyspace.state_key(cfg.swarm, k) for k in sorted(cfg.team | {cfg.sysid})])
            for sel in selectors:
                self._entities.append(s.declare_subscriber(sel, self._on_state, allowed_origin=remote))
            self._entities.append(
                s.declare_subscriber(keyspace.cmd_key(cfg.swarm), self._on_command)
            )
            self._entities.append(
                s.liveliness().declare_token(keyspace.alive_key(cfg.swarm, cfg.sysid))
            )
            self._entities.append(
                s.liveliness().declare_subscriber(
                    keyspace.alive_all(cfg.swarm), self._on_alive, history=True
                )
            )
        except Exception as e:
            self.close()
            raise LinkError(f"cannot declare zenoh entities: {e}") from e

    def close(self) -> None:
        """Undeclare everything (peers see our token go: a leave) and close our session."""
        undeclare_all(self._entities)
        if self._session is not None and self._given_session is None:
            try:
                self._session.close()
            except Exception as e:
                log.debug("session close: %s", e)
        self._session = None

    # ------------------------------------------------------------------ daemon side
    def publish_state(
        self,
        *,
        lat: float,
        lon: float,
        alt: float,
        vn: float,
        ve: float,
        vd: float,
        phase: int,
        epoch: int | None = None,
        command: int | None = None,
        flags: int = 0,
        time_s: float | None = None,
        team: int = 0,
        heard: int = 0,
    ) -> AgentState:
        """Sign and publish our state (degrees, metres AMSL, m/s NED); return what was sent.

        ``epoch``/``command`` default to :meth:`epoch_info` (the highest epoch seen), so a
        daemon without a phase manager still relays epochs. ``time_s`` defaults to the link's
        clock. Transport failures are counted (``send_errors``), never raised; a field out of
        range is a caller bug and raises ValueError. Pending acks are sent first.
        """
        if not 0 <= phase <= MAX_PHASE:
            raise ValueError(f"phase must be in 0..{MAX_PHASE}, got {phase}")
        self.service()
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            seq = self._seq
            self._phase = phase
            ep = self._epoch
        st = AgentState.from_si(
            sysid=self.config.sysid,
            seq=seq,
            time_s=self._clock() if time_s is None else time_s,
            lat=lat, lon=lon, alt=alt, vn=vn, ve=ve, vd=vd,
            phase=phase,
            epoch=ep.epoch if epoch is None else epoch,
            command=ep.command if command is None else command,
            flags=flags, team=team, heard=heard,
        )  # fmt: skip
        with self._lock:
            # (seq, stamp) tells ours from a twin's: both count their seqs up from 1.
            self._sent[seq] = st.time_ms
            self._sent_order.append(seq)
            while len(self._sent_order) > _OWN_SEQS:
                self._sent.pop(self._sent_order.popleft(), None)
        self._put(self._pub_state, st.encode(self._signer))
        return st

    def publish_event(self, code: int, text: str = "", value: int = 0) -> None:
        """Publish an event (phase change, warning...) on ``.../event/<sysid>``."""
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            seq, phase, epoch = self._seq, self._phase, self._epoch.epoch
        ev = Event(self.config.sysid, code, phase, epoch, seq, self._now_ms(), value, text)
        self._put(self._pub_event, ev.encode(self._signer))

    def publish_status(self, *, telemetry_rejected: int = 0, **fields: Any) -> Status:
        """Sign and publish our health (:meth:`protocol.messages.Status.from_si` fields, less
        sysid/seq/time_s/phase/rejected/clock_*, which the link fills in: ``rejected`` is its own
        refusals and ``telemetry_rejected``, the autopilot's fields the daemon refused); return
        what was sent."""
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            seq, phase = self._seq, self._phase
        worst = max(self.clock_offsets().items(), key=lambda kv: abs(kv[1]), default=None)
        st = Status.from_si(
            sysid=self.config.sysid, seq=seq, time_s=self._clock(), phase=phase,
            rejected={**self.rejected(), TELEMETRY: telemetry_rejected},
            clock_offset=None if worst is None else worst[1], clock_peer=0 if worst is None else worst[0],
            **fields,
        )
        self._put(self._pub_status, st.encode(self._signer))
        return st

    def service(self) -> None:
        """Send pending acks and clock warnings (called by :meth:`publish_state`; call it if
        you do not publish)."""
        with self._lock:
            pending = list(self._pending_acks)
            self._pending_acks.clear()
        for p in pending:
            self._send_ack(p.cmd, p.result, p.agent_epoch)
        self._clock_warnings()

    def clock_offsets(self) -> dict[int, float]:
        """Each peer's clock minus ours, seconds, as estimated from its states (see
        :class:`protocol.freshness.Freshness`); a peer refused for its offset is absent."""
        with self._lock:
            offs = self._rx.freshness.offsets()
        return {s: o * 1e-3 for s, o in offs.items() if s != self.config.sysid}

    def _clock_warnings(self) -> None:
        """Warn (log and event, each peer at most every ``_CLOCK_WARN_EVERY_S``) of a peer
        whose clock is past the warning threshold, or refused past the limit."""
        cfg = self.config
        with self._lock:
            offs = self._rx.freshness.offsets()
            refused = self._rx.freshness.clock_refusals()
        t = time.monotonic()
        out: list[tuple[str, float]] = []
        for sysid in sorted(set(offs) | set(refused)):
            n, x = refused.get(sysid, (0, 0.0))
            told_t, told_n = self._clock_told.get(sysid, (-1e9, 0))
            if t - told_t < _CLOCK_WARN_EVERY_S:
                continue
            if n > told_n:
                text = f"peer {sysid} clock {x * 1e-3:+.1f}s: refused"
                log.warning("peer %d: clock %+.1f s from ours, beyond peers.max_clock_offset = %g s: its states "
                            "are refused (%d so far)", sysid, x * 1e-3, cfg.max_clock_offset_s, n)
                out.append((text, x))
            elif sysid in offs and abs(offs[sysid]) > cfg.warn_clock_offset_s * 1000:
                text = f"peer {sysid} clock {offs[sysid] * 1e-3:+.1f}s"
                log.warning("peer %d: clock %+.2f s from ours (accepted: offset estimated; warning above %g s)",
                            sysid, offs[sysid] * 1e-3, cfg.warn_clock_offset_s)
                out.append((text, offs[sysid]))
            else:
                continue
            self._clock_told[sysid] = (t, n)
        for text, x in out:
            with self._lock:
                self._extra["clock_warnings"] += 1
            self.publish_event(EventCode.WARNING, text[:32], _clamp_i32(round(x)))

    def ack(self, cmd: OperatorCommand, result: AckResult = AckResult.ACCEPTED) -> None:
        """Ack ``cmd`` now (for ``auto_ack=False``: after the phase manager decided)."""
        with self._lock:
            agent_epoch = self._epoch.epoch
            self._decision = (cmd.epoch, AckResult(result))
        self._send_ack(cmd, result, agent_epoch)

    def view(self, now: float | None = None) -> dict[int, PeerEntry]:
        """The team as last heard: sysid -> entry, only peers whose state is fresh.

        ``now`` (UNIX s, the link's clock by default) sets the ages, each on the peer's clock
        corrected by its estimated offset (:meth:`clock_offsets`); a peer whose last state
        is older than ``stale_s`` is absent, whatever its token says. Our own sysid is absent.
        """
        now = self._clock() if now is None else now
        with self._lock:
            items = list(self._peers.items())
            alive = set(self._alive)
            offs = self._rx.freshness.offsets()
        out: dict[int, PeerEntry] = {}
        for sysid, (st, rx) in items:
            # On the peer's clock brought to ours: its delay beyond the least one seen.
            age = now - (st.time_ms - offs.get(sysid, 0.0)) * 1e-3
            if age <= self.config.stale_s:
                out[sysid] = PeerEntry(st, age, sysid in alive, rx)
        return out

    def members(self) -> frozenset[int]:
        """Sysids whose liveliness token is present: unauthenticated, a hint for the operator
        and the log that decides nothing (membership is :meth:`view`, see the module doc)."""
        with self._lock:
            return frozenset(self._alive)

    def take_membership_events(self) -> list[MembershipEvent]:
        """Token join/leave events since the last call, oldest first (hints, like :meth:`members`)."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def take_commands(self) -> list[OperatorCommand]:
        """Operator commands that advanced our epoch since the last call, oldest first."""
        with self._lock:
            out = list(self._commands)
            self._commands.clear()
        return out

    def epoch_info(self) -> EpochInfo:
        """The highest authenticated epoch seen (from the operator or a peer) and its command."""
        with self._lock:
            return self._epoch

    def counters(self) -> dict[str, int]:
        """Rejections per reason (decode, auth, foreign, future, stale, replay) and traffic.

        Extra keys: accepted, sent, send_errors, joins, leaves, commands, acks_sent, ignored
        (authenticated commands addressed to another agent), callback_errors (bugs caught),
        clock_refused (states refused for a clock offset beyond the limit; also in future or
        stale), clock_warnings (warnings sent), clock_resyncs (estimates restarted: a jump),
        bad_keys (a state or token whose key ends in no sysid; the states also in decode),
        oversize (payloads longer than their key's message, dropped uncopied; also in decode).
        """
        with self._lock:
            out = self._rx.rejected()
            out["accepted"] = self._rx.accepted
            out.update(self._extra)
            out["clock_refused"] = sum(n for n, _ in self._rx.freshness.clock_refusals().values())
            out["clock_resyncs"] = self._rx.freshness.resyncs
        return out

    def rejected(self) -> dict[str, int]:
        """Only the rejection counters, keyed as the report's ``rejected`` section."""
        c = self.counters()
        return {r: c[r] for r in REASONS}

    # ------------------------------------------------------------------ zenoh callbacks
    def _on_state(self, sample: Any) -> None:
        self._guard(self._handle_state, sample)

    def _handle_state(self, sample: Any) -> None:
        screened = self._screen(sample, MsgType.STATE, _STATE_SIZE, per_agent=True)
        if screened is None:
            return
        key, data = screened
        now = self._clock()
        if keyspace.try_sysid_of(key) == self.config.sysid:
            self._own_key_state(data, now, key)
            return
        with self._lock:
            msg = self._accept(data, now, key)
            if msg is None:
                return
            if not isinstance(msg, AgentState):  # unreachable after _screen: kept as the rule
                self._reject(CodecError("decode", f"{type(msg).__name__} on {key!r}"))
                return
            if msg.sysid == self.config.sysid:
                self._reject(CodecError("foreign", f"another agent claims our sysid {msg.sysid}"))
                return
            self._peers[msg.sysid] = (msg, now)
            if supersedes(msg.epoch, self._epoch.epoch) and msg.command != CommandCode.NONE:
                # We missed the command (or joined late): follow the authenticated peer.
                self._epoch = EpochInfo(msg.epoch, CommandCode(msg.command), msg.sysid, "peer", now)
                log.info("epoch %d (%s) adopted from peer %d", msg.epoch, self._epoch.command.name,
                         msg.sysid)  # fmt: skip

    def _own_key_state(self, data: bytes, now: float, key: str) -> None:
        """A state on our own sysid's key: never a peer (refused as foreign), but if it is
        authenticated, fresh and of a seq we did not send, another daemon flies our sysid."""
        with self._lock:
            try:
                msg = decode(data, self._signer)
            except CodecError as e:  # a keyless sender proves nothing: counted as what it is
                self._reject(e)
                return
            self._reject(CodecError("foreign", f"a state on our own sysid's key {key}"))
            fresh = abs(msg.time_ms - now * 1000) <= self.config.stale_s * 1000 + _TWIN_SLACK_MS
            if isinstance(msg, AgentState) and msg.sysid == self.config.sysid and fresh \
                    and self._sent.get(msg.seq) != msg.time_ms:
                self._twins.append((time.monotonic(), msg.seq, bool(msg.flags & Flag.HOLD), msg.time_ms))

    def _recent_twins(self, window_s: float) -> list[tuple[float, int, bool, int]]:
        """The twin's states (wall, seq, holds, time_ms) seen within ``window_s``; under the lock."""
        t = time.monotonic()
        return [e for e in self._twins if t - e[0] <= window_s]

    def twin(self, window_s: float = 5.0, count: int = 3) -> int | None:
        """Another daemon publishing our sysid: the highest seq it sent within ``window_s``
        (seen at least ``count`` times, so that one stray capture is not a twin); else None.

        Seqs count up from the start, so the daemon with the lower seq is the later one."""
        seqs = self.twin_seqs(window_s, count)
        return None if seqs is None else seqs[0]

    def twin_seqs(self, window_s: float = 5.0, count: int = 3) -> tuple[int, int] | None:
        """The twin's highest seq (as :meth:`twin`) and ours at the same autopilot time, or None.

        Both daemons stamp their states with the one autopilot's time, so the two seqs of one
        stamp compare their starts. Our seq now would not: the twin's state is a latency old, and
        at 10x that is tens of seqs, by which each of two twins saw the other as the later."""
        with self._lock:
            seen = self._recent_twins(window_s)
            if len(seen) < count:
                return None
            _, q, _, ms = max(seen, key=lambda e: (e[1], e[3]))
            ours = [s for s, sent_ms in self._sent.items() if sent_ms <= ms]
            return q, max(ours) if ours else min(self._sent, default=self._seq)

    def twin_holds(self, window_s: float = 5.0) -> bool:
        """Whether every state of the twin within ``window_s`` says it holds (Flag.HOLD): it
        does not command, as a daemon that refused at its start-up says in the states it sends
        to be reported."""
        with self._lock:
            holds = [h for _, _, h, _ in self._recent_twins(window_s)]
        return bool(holds) and all(holds)

    @property
    def seq(self) -> int:
        """The last seq this link sent (any message kind)."""
        with self._lock:
            return self._seq

    def _on_command(self, sample: Any) -> None:
        self._guard(self._handle_command, sample)

    def _handle_command(self, sample: Any) -> None:
        screened = self._screen(sample, MsgType.COMMAND, _COMMAND_SIZE, per_agent=False)
        if screened is None:
            return
        key, data = screened
        now = self._clock()
        with self._lock:
            msg = self._accept(data, now, key)
            if msg is None:
                return
            if not isinstance(msg, OperatorCommand):
                self._reject(CodecError("decode", f"{type(msg).__name__} on the command key"))
                return
            if msg.target not in (0, self.config.sysid):
                self._extra["ignored"] += 1
                return
            self._extra["commands"] += 1
            advances = supersedes(msg.epoch, self._epoch.epoch)
            if advances:
                self._epoch = EpochInfo(msg.epoch, CommandCode(msg.code), msg.sender, "operator", now)
                self._commands.append(msg)
                result = AckResult.ACCEPTED
                log.info("command %s epoch %d from %d", self._epoch.command.name, msg.epoch,
                         msg.sender)  # fmt: skip
            elif msg.epoch == self._epoch.epoch:
                # A resend, or we already followed a peer into it: repeat the daemon's decision.
                last_epoch, last_result = self._decision
                result = last_result if last_epoch == msg.epoch else AckResult.ACCEPTED
            else:
                result = AckResult.OUTDATED
            # Duplicates and outdated commands need no decision: always answered. A command
            # that advances the epoch waits for the daemon's ack() unless auto_ack.
            if self.config.auto_ack or not advances:
                self._pending_acks.append(_Pending(msg, result, self._epoch.epoch))

    def _on_alive(self, sample: Any) -> None:
        self._guard(self._handle_alive, sample)

    def _handle_alive(self, sample: Any) -> None:
        import zenoh

        now = self._clock()
        key = str(sample.key_expr)
        sysid = keyspace.try_sysid_of(key)
        if sysid is None:
            with self._lock:
                self._extra["bad_keys"] += 1
                self._log_drop("bad key", f"liveliness token on {_shown(key)}: no sysid 1..255 at its end")
            return
        if sysid == self.config.sysid:
            return
        team = self.config.team
        if team is not None and sysid not in team:
            return  # tokens are unauthenticated; outsiders' are not even worth an event
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                if sysid in self._alive:
                    # Not a reason to drop the peer: anyone can declare and drop its token.
                    # A peer that left stops sending states, and goes stale within stale_s.
                    self._alive.discard(sysid)
                    self._extra["leaves"] += 1
                    self._events.append(MembershipEvent("leave", sysid, now))
            elif sysid not in self._alive:
                self._alive.add(sysid)
                self._extra["joins"] += 1
                self._events.append(MembershipEvent("join", sysid, now))

    # ------------------------------------------------------------------ helpers
    def _guard(self, handler: Callable[[Any], None], sample: Any) -> None:
        """Run a callback body; a bug in it must not kill Zenoh's thread or the daemon."""
        try:
            handler(sample)
        except Exception:
            with self._lock:
                self._extra["callback_errors"] += 1
                held = self._logs.admit("callback error", time.monotonic())
            if held is not None:  # a bug that fires per message must not fill the disk either
                log.exception("peer link callback failed on %s%s", _shown(getattr(sample, "key_expr", "?")),
                              suffix(held))

    def _screen(self, sample: Any, mtype: MsgType, size: int, *, per_agent: bool) -> tuple[str, bytes] | None:
        """``(key, payload)`` of a sample worth authenticating, or None (counted, logged).

        Cheapest check first: the length (no copy), the key, the header against both."""
        n = _length(sample)
        if n != size:
            with self._lock:
                if n is not None and n > size:
                    self._extra["oversize"] += 1
                self._reject(CodecError("decode", f"{'unreadable' if n is None else n} bytes on the "
                                        f"{mtype.name.lower()} key, not {size}"))
            return None
        key = str(sample.key_expr)
        sysid = keyspace.try_sysid_of(key) if per_agent else 0
        if sysid is None:
            with self._lock:
                self._extra["bad_keys"] += 1
                self._reject(CodecError("decode", f"no sysid 1..255 at the end of {_shown(key)}"))
            return None
        data = _payload(sample)
        if data is None or len(data) != size or data[1] != mtype or (per_agent and data[2] != sysid):
            # Signed or not, a message on another's key (or of another type) is refused: the
            # tag need not be computed to know.
            with self._lock:
                self._reject(CodecError("decode", f"header does not match {_shown(key)}"))
            return None
        return key, data

    def _accept(self, data: bytes, now: float, key: str) -> Any | None:
        """Receiver.accept under the lock; None (counted, logged) on refusal."""
        try:
            return self._rx.accept(data, round(now * 1000))
        except CodecError as e:
            self._log_drop(e.reason, f"{_shown(key)}: {e.detail}")
            return None

    def _reject(self, e: CodecError) -> None:
        """Count a refusal decided here (under the lock) and log it, rate-limited."""
        self._rx.count(e.reason)
        self._log_drop(e.reason, e.detail)

    def _log_drop(self, reason: str, detail: str) -> None:
        held = self._logs.admit(reason, time.monotonic())
        if held is not None:
            log.warning("dropped %s: %s; counted, at most one line per %g s%s", reason, detail, _LOG_EVERY_S,
                        suffix(held))

    def _send_ack(self, cmd: OperatorCommand, result: AckResult, agent_epoch: int) -> None:
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            seq, phase = self._seq, self._phase
        a = Ack(
            sysid=self.config.sysid, code=cmd.code, result=result, phase=phase,
            cmd_sender=cmd.sender, epoch=cmd.epoch, agent_epoch=agent_epoch, seq=seq,
            cmd_seq=cmd.seq, time_ms=self._now_ms(),
        )  # fmt: skip
        if self._put(self._pub_ack, a.encode(self._signer)):
            with self._lock:
                self._extra["acks_sent"] += 1

    def _put(self, publisher: Any, payload: bytes) -> bool:
        if publisher is None:
            with self._lock:
                self._extra["send_errors"] += 1
            return False
        try:
            publisher.put(payload)
        except Exception as e:  # session closed under us, etc.: count, log, carry on
            with self._lock:
                self._extra["send_errors"] += 1
            log.debug("put failed: %s", e)
            return False
        with self._lock:
            self._extra["sent"] += 1
        return True

    def _now_ms(self) -> int:
        return round(self._clock() * 1000)


_SEQ_START: Final = 64
_OWN_SEQS: Final = 512  # ~40 s of our states at 10 Hz with the other kinds between them
# ms beyond the staleness limit a twin's stamp may be off ours: its autopilot is ours, but its
# clock estimate is its own (2.2 s apart at 10x). A replay of our own recent states is told
# by its (seq, stamp), which we keep for longer than that.
_TWIN_SLACK_MS: Final = 10000


def _payload(sample: Any) -> bytes | None:
    try:
        return sample.payload.to_bytes()
    except Exception:
        return None


def _length(sample: Any) -> int | None:
    """The payload's length without copying it out of Zenoh (``len`` of a ZBytes); None if
    there is none to read."""
    try:
        n = len(sample.payload)
    except Exception:
        return None
    return n if isinstance(n, int) else None


def _shown(key: object) -> str:
    """A key as a log line may show it: quoted, escaped (no forged line breaks), at most 80 characters."""
    try:
        text = repr(str(key))
    except Exception:  # a hostile object's __str__
        return "?"
    return text if len(text) <= 80 else text[:77] + "..."


def _clamp_i32(v: int) -> int:
    return max(-(2**31), min(2**31 - 1, v))


def team_of(sysids: Iterable[int]) -> frozenset[int]:
    """Convenience: a team set for :class:`PeerLinkConfig`."""
    return frozenset(int(s) for s in sysids)
