"""What the ground station knows of a swarm: each agent's last state and status, membership.

:class:`SwarmView` subscribes, on an open Zenoh session, to one swarm's ``state/*``,
``status/*``, ``event/*`` and liveliness ``alive/*``. Everything but the tokens is signed:
a payload is authenticated first and checked for freshness on the swarm's clock
(:class:`gcs.swarmclock.SwarmClock`), and whatever fails is counted under its reason
(:meth:`SwarmView.rejected`) and otherwise ignored -- in particular it never creates an agent.

The clock follows one agent's states (the *reference*: the first heard, until it has been
silent for ``live_s``), because the agents' autopilot clocks may be seconds apart; every
agent's offset from it is estimated from its states (:class:`protocol.freshness.Freshness`
with clocks) and its states, statuses and events are judged on its own clock
(:meth:`SwarmView.clock_offset`); if more agents are refused for their clocks (beyond
``clocks.max_offset_ms``) than accepted, the reference was the odd one and another is taken.
What may move the clock is restricted: only authenticated
states, on their own key, strictly newer than the last one observed from the same sender. A
forgery (no valid tag) never reaches it; a replay (not newer) never does either. States are
observed *before* the freshness check: at start-up the clock falls back to the GCS's UNIX time,
and a SITL running 10x has long left that behind -- every state would be "from the future"
and the clock could never learn.

Liveliness tokens carry no tag: they only say who claims to be there, and anyone on the
network can declare one. Members (:meth:`SwarmView.members`, what ``go`` waits for and
addresses) are the agents whose authenticated states arrived within ``live_s``; a token alone
is shown to the operator as "token only" (:meth:`SwarmView.token_only`) and decides nothing: a
keyless peer's ``alive/7`` once made ``vl-gcs go`` refuse, waiting for 7's state.

Hostile input is refused cheaply and counted: a payload whose length (read without copying it)
is not its key's message size (:func:`protocol.messages.size_of`; ``oversize`` if longer), a
key that ends in no sysid (``bad_keys``: strict ASCII 1..255), a header that does not match its
key, and only then the tag. Log lines about drops are rate-limited per reason.

Thread-safety: Zenoh runs the callbacks on its own threads; every access goes through one
re-entrant :class:`threading.Condition`, which :meth:`SwarmView.wait_for` waits on.
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

from gcs.swarmclock import SwarmClock
from protocol import keyspace
from protocol.errors import REASONS, CodecError
from protocol.freshness import ClockConfig, FreshnessConfig, Receiver
from protocol.messages import AgentState, Event, Message, MsgType, Status, decode, size_of
from protocol.ratelimit import LogLimiter, suffix
from protocol.shared.zenoh_session import undeclare_all
from protocol.signing import KeyLike, as_signer

log = logging.getLogger("vlswarm.gcs")

_LOG_EVERY_S = 5.0  # at most one log line per reason this often
_TYPES: dict[type, MsgType] = {AgentState: MsgType.STATE, Status: MsgType.STATUS, Event: MsgType.EVENT}


@dataclass(frozen=True)
class ViewConfig:
    """``live_s`` (wall s): a member without a token is live while a state arrived this recently.
    ``forget_s`` (wall s): a silent agent without token is dropped from :meth:`SwarmView.agents`
    after this (before that it shows as lost). ``events_kept``: the last events remembered."""

    live_s: float = 2.0
    forget_s: float = 120.0
    events_kept: int = 100
    freshness: FreshnessConfig | None = None
    clocks: ClockConfig = field(default_factory=ClockConfig)  # agents' clock offsets: limit, warning


@dataclass(frozen=True)
class AgentView:
    """One agent as last heard. ``*_rx`` are wall (monotonic) times of reception."""

    sysid: int
    state: AgentState | None
    status: Status | None
    state_rx: float | None
    status_rx: float | None
    alive: bool
    heard_s: float | None = None  # wall seconds since its last state, when the snapshot was taken
    fresh: bool = False  # its last state arrived within ViewConfig.live_s


class SwarmView:
    """Live picture of one swarm over an open Zenoh session. A context manager.

    ``clock``: the swarm clock to feed and to judge freshness with (a new one if None); pass
    it on to a :class:`protocol.commander.Commander` so commands are stamped in swarm time.
    ``wall``: the monotonic clock for reception times.
    """

    def __init__(
        self,
        session: Any,
        swarm: str,
        key: KeyLike,
        *,
        clock: SwarmClock | None = None,
        config: ViewConfig | None = None,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        self.swarm = keyspace.check_swarm(swarm)
        self.config = config or ViewConfig()
        self.clock = clock or SwarmClock(wall)
        self._session = session
        self._signer = as_signer(key)
        self._wall = wall
        self._rx = Receiver(self._signer, freshness=self.config.freshness, clocks=self.config.clocks)
        self._ref: int | None = None  # the agent whose clock self.clock follows
        self._cond = threading.Condition()  # re-entrant: predicates may call our methods
        self._states: dict[int, tuple[AgentState, float]] = {}
        self._statuses: dict[int, tuple[Status, float]] = {}
        self._alive: set[int] = set()
        self._clock_marks: dict[int, tuple[int, int]] = {}  # per sender: newest (time_ms, seq) observed
        self._events: deque[Event] = deque(maxlen=self.config.events_kept)
        self._callback_errors = 0
        self._unjudged = 0
        self._bad_keys = 0
        self._oversize = 0
        self._logs = LogLimiter(_LOG_EVERY_S)
        self._entities: list[Any] = []

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> SwarmView:
        s = self._session
        try:
            self._entities = [
                s.declare_subscriber(keyspace.state_all(self.swarm), self._on_state),
                s.declare_subscriber(keyspace.status_all(self.swarm), self._on_status),
                s.declare_subscriber(keyspace.event_all(self.swarm), self._on_event),
                s.liveliness().declare_subscriber(keyspace.alive_all(self.swarm), self._on_alive, history=True),
            ]
        except Exception:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        undeclare_all(self._entities)

    # ------------------------------------------------------------------ queries
    def members(self) -> frozenset[int]:
        """Sysids whose last authenticated state arrived within ``live_s`` (tokens do not count)."""
        with self._cond:
            now = self._wall()
            return frozenset(k for k, (_, rx) in self._states.items() if now - rx <= self.config.live_s)

    def token_only(self) -> frozenset[int]:
        """Sysids with a liveliness token and no state heard within ``live_s``: shown, not members."""
        with self._cond:
            return frozenset(self._alive - self.members())

    def agents(self) -> dict[int, AgentView]:
        """Every agent known and not forgotten (live or lost), by sysid."""
        with self._cond:
            now = self._wall()
            out: dict[int, AgentView] = {}
            for k in sorted(set(self._states) | set(self._statuses) | self._alive):
                st = self._states.get(k)
                stat = self._statuses.get(k)
                last = max((x[1] for x in (st, stat) if x is not None), default=None)
                if k not in self._alive and last is not None and now - last > self.config.forget_s:
                    continue
                heard = None if st is None else now - st[1]
                out[k] = AgentView(
                    k, st[0] if st else None, stat[0] if stat else None,
                    st[1] if st else None, stat[1] if stat else None, k in self._alive,
                    heard, heard is not None and heard <= self.config.live_s,
                )  # fmt: skip
            return out

    def agent(self, sysid: int) -> AgentView | None:
        """One agent (None if unknown)."""
        return self.agents().get(sysid)

    def link_age(self, sysid: int) -> float | None:
        """Seconds since the timestamp of its last state, on its clock brought to the swarm's
        (None: no state)."""
        with self._cond:
            st = self._states.get(sysid)
            if st is None:
                return None
            off = self._rx.freshness.offset_ms(sysid) or 0.0
            return self.clock.now() - (st[0].time_ms - off) * 1e-3

    def clock_offset(self, sysid: int) -> float | None:
        """Its autopilot's clock minus the swarm clock's (the reference agent's), s (None: no
        state accepted)."""
        with self._cond:
            off = self._rx.freshness.offset_ms(sysid)
            return None if off is None else off * 1e-3

    def clock_offsets(self) -> dict[int, float]:
        """Each accepted agent's autopilot clock minus the team's median clock, s.

        Relative to the median, not to the reference, so that the odd clock is the one shown
        off whichever agent happened to be heard first (with 1-3 on one clock and 4 at +3 s,
        4 reads +3 even when it is the reference)."""
        with self._cond:
            offs = {k: x * 1e-3 for k, x in self._rx.freshness.offsets().items()}
        if not offs:
            return {}
        mid = statistics.median(offs.values())
        return {k: x - mid for k, x in offs.items()}

    @property
    def clock_reference(self) -> int | None:
        """The agent whose clock the swarm clock follows (None: none heard yet)."""
        with self._cond:
            return self._ref

    def clock_refused(self) -> dict[int, float]:
        """Agents refused for a clock offset beyond the limit: sysid -> the last offset seen, s."""
        with self._cond:
            return {k: x * 1e-3 for k, (_, x) in self._rx.freshness.clock_refusals().items()}

    def max_epoch(self) -> int:
        """The highest command epoch carried by any agent's last state."""
        with self._cond:
            return max((st.epoch for st, _ in self._states.values()), default=0)

    def events(self) -> list[Event]:
        """The last events heard, oldest first."""
        with self._cond:
            return list(self._events)

    def rejected(self) -> dict[str, int]:
        """What this view refused, per reason of :data:`protocol.errors.REASONS`."""
        with self._cond:
            return self._rx.rejected()

    @property
    def unjudged(self) -> int:
        """Authenticated messages skipped because the clock was not fitted yet (statuses,
        events, states of agents other than the clock's reference)."""
        with self._cond:
            return self._unjudged

    @property
    def bad_keys(self) -> int:
        """States, statuses, events and tokens dropped for a key that ends in no sysid 1..255
        (the messages among them also counted as ``decode``)."""
        with self._cond:
            return self._bad_keys

    @property
    def oversize(self) -> int:
        """Payloads longer than their key's message, dropped uncopied (also counted as ``decode``)."""
        with self._cond:
            return self._oversize

    @property
    def callback_errors(self) -> int:
        """Bugs caught in callbacks (should stay 0)."""
        with self._cond:
            return self._callback_errors

    def wait_for(self, predicate: Callable[[SwarmView], bool], timeout: float) -> bool:
        """Wait until ``predicate(view)`` holds (re-checked on every message), or ``timeout`` s.

        Returns the predicate's last value. The predicate runs under the view's lock, and may
        call the view's methods.
        """
        with self._cond:
            return bool(self._cond.wait_for(lambda: predicate(self), timeout=max(0.0, timeout)))

    def notify(self) -> None:
        """Wake :meth:`wait_for` (e.g. when the predicate depends on something else)."""
        with self._cond:
            self._cond.notify_all()

    # ------------------------------------------------------------------ callbacks
    def _on_state(self, sample: Any) -> None:
        self._guard(self._handle, sample, AgentState)

    def _on_status(self, sample: Any) -> None:
        self._guard(self._handle, sample, Status)

    def _on_event(self, sample: Any) -> None:
        self._guard(self._handle, sample, Event)

    def _handle(self, sample: Any, kind: type) -> None:
        screened = self._screen(sample, _TYPES[kind])
        if screened is None:
            return
        key, data = screened
        rx_wall = self._wall()
        with self._cond:
            msg = self._authenticate(data, key, kind)
            if msg is None:
                return
            if isinstance(msg, AgentState):
                self._observe_clock(msg)
            if not self.clock.synced and not (isinstance(msg, AgentState) and msg.sysid == self._ref):
                # The swarm's rate is not known yet (the first states only give its time, and a
                # SITL may run 10x): only the reference's states can be judged, the others'
                # offsets not learnt. Not the sender's fault, and another comes within a second:
                # skip it, do not count it as a rejection.
                self._unjudged += 1
                return
            if not isinstance(msg, AgentState) and self._rx.freshness.offset_ms(msg.sender) is None:
                # Its clock is not known until one of its states is accepted (it may be seconds
                # off ours): likewise skipped, not refused.
                self._unjudged += 1
                return
            try:
                msg = self._rx.accept(data, round(self.clock.now() * 1000))
            except CodecError:
                return  # counted by the receiver (stale, future, replay)
            if isinstance(msg, AgentState):
                self._states[msg.sysid] = (msg, rx_wall)
            elif isinstance(msg, Status):
                self._statuses[msg.sysid] = (msg, rx_wall)
            else:
                self._events.append(msg)  # type: ignore[arg-type]
            self._cond.notify_all()

    def _screen(self, sample: Any, mtype: MsgType) -> tuple[str, bytes] | None:
        """``(key, payload)`` worth authenticating, or None (counted). Cheapest check first:
        the length Zenoh reports (an oversize payload is never copied), the key, the header."""
        size = size_of(mtype)
        try:
            n: int | None = len(sample.payload)
        except Exception:
            n = None
        if n != size:
            with self._cond:
                if n is not None and n > size:
                    self._oversize += 1
                self._drop(CodecError("decode", f"{n} bytes on the {mtype.name.lower()} key, not {size}"))
            return None
        key = str(sample.key_expr)
        sysid = keyspace.try_sysid_of(key)
        if sysid is None:
            with self._cond:
                self._bad_keys += 1
                self._drop(CodecError("decode", f"no sysid 1..255 at the end of {_shown(key)}"))
            return None
        try:
            data = sample.payload.to_bytes()
        except Exception:
            data = b""
        if len(data) != size or data[1] != mtype or data[2] != sysid:
            # Signed or not, a message on another's key (or of another type): no tag needed to tell.
            with self._cond:
                self._drop(CodecError("decode", f"header does not match {_shown(key)}"))
            return None
        return key, data

    def _drop(self, e: CodecError) -> None:
        """Count a refusal (under the lock); log it at debug, one line per reason per 5 s."""
        self._rx.count(e.reason)
        held = self._logs.admit(e.reason, self._wall())
        if held is not None:
            log.debug("dropped %s: %s%s", e.reason, e.detail, suffix(held))

    def _authenticate(self, data: bytes, key: str, kind: type) -> Message | None:
        """Decode and check the tag; count and return None if it fails."""
        try:
            msg = decode(data, self._signer)
            if not isinstance(msg, kind):  # unreachable after _screen: kept as the rule
                raise CodecError("decode", f"{type(msg).__name__} from {msg.sender} on {_shown(key)}")
        except CodecError as e:
            self._drop(e)
            return None
        return msg

    def _observe_clock(self, st: AgentState) -> None:
        mark = (st.time_ms, st.seq)
        last = self._clock_marks.get(st.sysid)
        if last is not None and mark <= last:  # a replay is never newer: it cannot move the clock
            return
        self._clock_marks[st.sysid] = mark
        if st.sysid != self._ref:
            fr = self._rx.freshness
            refused = set(fr.clock_refusals()) - set(fr.offsets())
            if st.sysid in refused and len(refused) > len(fr.offsets()):
                # More agents refused for their clock than accepted: the reference is the odd
                # one (a GPS without the time). Follow this one's clock and learn afresh.
                log.warning("agents %s refused for their clocks, more than accepted: following %d's clock",
                            sorted(refused), st.sysid)
                self._ref = st.sysid
                fr.reset_clocks()
                self.clock.reset()
                self.clock.observe(st.time_s)
                return
            ref = self._states.get(self._ref) if self._ref is not None else None
            if self._ref is not None and (ref is None or self._wall() - ref[1] <= self.config.live_s):
                return  # the reference is alive (or was not even accepted yet): keep its clock
            off = self._rx.freshness.offset_ms(st.sysid)
            if self._ref is not None and off is not None:
                # Follow the new reference's clock from here on, without a jump in anyone's age.
                self.clock.shift(off * 1e-3)
                self._rx.freshness.shift_offsets(off)
            self._ref = st.sysid
        self.clock.observe(st.time_s)

    def _on_alive(self, sample: Any) -> None:
        self._guard(self._handle_alive, sample)

    def _handle_alive(self, sample: Any) -> None:
        import zenoh

        sysid = keyspace.try_sysid_of(str(sample.key_expr))
        with self._cond:
            if sysid is None:
                self._bad_keys += 1
                held = self._logs.admit("bad key", self._wall())
                if held is not None:
                    log.debug("dropped a liveliness token on %s%s", _shown(sample.key_expr), suffix(held))
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(sysid)
            else:
                self._alive.add(sysid)
            self._cond.notify_all()

    def _guard(self, handler: Callable[..., None], *args: Any) -> None:
        # A bug here must not kill Zenoh's callback thread, nor go unnoticed.
        try:
            handler(*args)
        except Exception:
            with self._cond:
                self._callback_errors += 1
                held = self._logs.admit("callback error", self._wall())
            if held is not None:  # a bug that fires per message: one traceback per 5 s
                log.exception("gcs view callback failed%s", suffix(held))


def _shown(key: object) -> str:
    """A key as a log line may show it: quoted, escaped, at most 80 characters."""
    try:
        text = repr(str(key))
    except Exception:  # a hostile object's __str__
        return "?"
    return text if len(text) <= 80 else text[:77] + "..."


__all__ = ["REASONS", "AgentView", "SwarmView", "ViewConfig"]
