"""Wire formats: versioned, fixed-size little-endian binary layouts, each followed by a tag.

Every payload is ``body || tag`` where ``body`` starts with three bytes common to all
messages -- ``version`` (:data:`VERSION`), ``type`` (:class:`MsgType`), ``sender`` (MAVLink
sysid 1..255 of the agent, or the operator's id) -- and ``tag`` is the 16-byte
HMAC-SHA256-128 of :mod:`protocol.signing`. Sizes are fixed per type, so a payload of any
other length is refused before any field is read.

Layouts (``struct`` format, little-endian, no padding):

=============== ======================================================= ===== =========
message         fields                                                  body  with tag
=============== ======================================================= ===== =========
AgentState      ver type sysid phase | seq:u32 time_ms:u64 |             47    63 (<=64)
                lat:i32 lon:i32 alt_mm:i32 | vn ve vd:i16 cm/s |
                epoch:u16 command:u8 flags:u16 | team:u32 heard:u32
OperatorCommand ver type sender code target | epoch:u16 seq:u32          23    39
                time_ms:u64 param:i32
Ack             ver type sysid code result phase cmd_sender |            27    43
                epoch:u16 agent_epoch:u16 seq:u32 cmd_seq:u32 time_ms:u64
Event           ver type sysid code phase | epoch:u16 seq:u32            55    71
                time_ms:u64 value:i32 text:32s (UTF-8, NUL padded)
Status          ver type sysid phase | seq:u32 time_ms:u64 |             42    58
                mode:u8 health:u8 airspeed:u16 cm/s slot:u16 dm |
                peers:u8 telemetry_age:u16 ms | rejected:6*u16 | nacks:u16 |
                clock_offset:i16 ms clock_peer:u8
=============== ======================================================= ===== =========

Units follow MAVLink's GLOBAL_POSITION_INT so the daemon copies them without conversion:
lat/lon in 1e-7 degree, altitude above mean sea level in millimetres, velocity North, East,
Down in cm/s. ``time_ms`` is the sender's UNIX time in milliseconds (the autopilot's clock on
an agent); with the per-sender ``seq`` it feeds the replay and staleness checks of
:mod:`protocol.freshness`.

``epoch`` counts operator commands: the operator gives each new command a fresh, larger
epoch; every agent carries in its state the highest epoch it has adopted and the ``command``
code that set it, so an agent that missed the command can follow its peers. ``flags`` is
opaque here: the phase manager defines its bits. ``team`` and ``heard`` (version 2) are the
sender's agreed team and the peers it hears, bit i for the mission's ``team.sysids[i]``
(onboard/agent/membership.py); version-1 payloads are refused as an unsupported version.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Final

from .errors import CodecError
from .signing import TAG_SIZE, KeyLike, as_signer

VERSION: Final[int] = 2  # 2: the state carries the team and heard masks
MAX_PHASE: Final[int] = 4
TEXT_SIZE: Final[int] = 32


class MsgType(IntEnum):
    """Second byte of every payload."""

    STATE = 1
    COMMAND = 2
    ACK = 3
    EVENT = 4
    STATUS = 5


class CommandCode(IntEnum):
    """Operator commands. NONE appears only in states, before any command (epoch 0)."""

    NONE = 0
    GO = 1  # start phase 2 (transition), Section III-A
    ABORT = 2  # stop coordinating, hold/loiter where you are
    ABORT_RTL = 3  # stop coordinating, return to launch


class AckResult(IntEnum):
    """An agent's answer to a command."""

    ACCEPTED = 0  # adopted (or already in that epoch)
    REJECTED = 1  # authenticated and current, but refused by the phase manager
    OUTDATED = 2  # the command's epoch is older than the one the agent is in


class EventCode(IntEnum):
    """Known event codes; any u8 decodes, so newer senders' codes do not break old GCSs."""

    INFO = 0
    PHASE_CHANGE = 1
    WARNING = 2
    ERROR = 3
    PEER_JOIN = 4
    PEER_LEAVE = 5
    MISSION_COMPLETE = 6


_STATE = struct.Struct("<BBBBIQiiihhhHBHII")
_COMMAND = struct.Struct("<BBBBBHIQi")
_ACK = struct.Struct("<BBBBBBBHHIIQ")
_EVENT = struct.Struct(f"<BBBBBHIQi{TEXT_SIZE}s")
_STATUS = struct.Struct("<BBBBIQBBHHBH7HHhB")

STATE_SIZE: Final[int] = _STATE.size + TAG_SIZE
COMMAND_SIZE: Final[int] = _COMMAND.size + TAG_SIZE
ACK_SIZE: Final[int] = _ACK.size + TAG_SIZE
EVENT_SIZE: Final[int] = _EVENT.size + TAG_SIZE
STATUS_SIZE: Final[int] = _STATUS.size + TAG_SIZE

_SIZES: Final[dict[int, int]] = {
    MsgType.STATE: STATE_SIZE,
    MsgType.COMMAND: COMMAND_SIZE,
    MsgType.ACK: ACK_SIZE,
    MsgType.EVENT: EVENT_SIZE,
    MsgType.STATUS: STATUS_SIZE,
}



#: The largest payload of any message type (an Event, 71 bytes).
MAX_SIZE: Final[int] = max(_SIZES.values())


def size_of(mtype: int) -> int:
    """The one payload size of message type ``mtype`` (tag included); KeyError if unknown.

    What a subscriber checks on the length Zenoh reports, before copying the payload: a key
    carries one type, so anything of another length is refused without being read (a flood
    of 1 MB payloads otherwise cost a copy each, and memory the allocator kept)."""
    return _SIZES[mtype]


_I16 = (-32768, 32767)
_I32 = (-(2**31), 2**31 - 1)


def _clamp(x: float, lo_hi: tuple[int, int], nan: int | None = None) -> int:
    """``x`` rounded into ``lo_hi``; +-inf to the bound; NaN to ``nan``, or ValueError if None.

    ``round(inf)`` raises OverflowError and ``round(nan)`` ValueError: an infinite airspeed from
    a broken autopilot once crashed a daemon here.
    """
    lo, hi = lo_hi
    x = float(x)
    if math.isnan(x):
        if nan is None:
            raise ValueError("not a number")
        return nan
    if math.isinf(x):
        return hi if x > 0 else lo
    return max(lo, min(hi, round(x)))


def _field(name: str, x: float, lo_hi: tuple[int, int]) -> int:
    """A field that has no "unknown" value: NaN is refused (ValueError naming it), inf clamped."""
    try:
        return _clamp(x, lo_hi)
    except ValueError:
        raise ValueError(f"{name} = {x!r}: not a finite number") from None


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise CodecError("decode", what)


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    # Used when *encoding*: a caller bug, not bad input, so a ValueError rather than CodecError.
    if not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} outside {lo}..{hi}")


def _seal(layout: struct.Struct, what: str, key: KeyLike, *fields: object) -> bytes:
    """Pack ``fields`` with ``layout`` and append the tag: ``body || tag``."""
    try:
        body = layout.pack(*fields)
    except struct.error as e:
        raise ValueError(f"{what} field out of range: {e}") from e
    return body + as_signer(key).tag(body)


@dataclass(frozen=True, slots=True)
class AgentState:
    """One agent's state, published 10 times a second."""

    sysid: int
    seq: int
    time_ms: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    vn_cms: int
    ve_cms: int
    vd_cms: int
    phase: int
    epoch: int = 0
    command: int = CommandCode.NONE
    flags: int = 0
    team: int = 0
    heard: int = 0

    @property
    def sender(self) -> int:
        """The sysid (every message has a ``sender``)."""
        return self.sysid

    @property
    def lat(self) -> float:
        """Latitude, degrees."""
        return self.lat_e7 * 1e-7

    @property
    def lon(self) -> float:
        """Longitude, degrees."""
        return self.lon_e7 * 1e-7

    @property
    def alt(self) -> float:
        """Altitude above mean sea level, metres."""
        return self.alt_mm * 1e-3

    @property
    def vel_ned(self) -> tuple[float, float, float]:
        """Velocity North, East, Down in m/s."""
        return (self.vn_cms * 0.01, self.ve_cms * 0.01, self.vd_cms * 0.01)

    @property
    def time_s(self) -> float:
        """Timestamp, UNIX seconds."""
        return self.time_ms * 1e-3

    @classmethod
    def from_si(
        cls,
        *,
        sysid: int,
        seq: int,
        time_s: float,
        lat: float,
        lon: float,
        alt: float,
        vn: float,
        ve: float,
        vd: float,
        phase: int,
        epoch: int = 0,
        command: int = CommandCode.NONE,
        flags: int = 0,
        team: int = 0,
        heard: int = 0,
    ) -> AgentState:
        """Build from degrees, metres, m/s and UNIX seconds (rounded; speeds clamped to int16).

        A non-finite time, latitude, longitude or altitude is refused (ValueError naming it):
        clamped, it would be a real place; infinite speeds are clamped, NaN ones refused.
        """
        if not (math.isfinite(time_s) and 0 <= time_s < 2**64 / 1000):
            raise ValueError(f"time_s = {time_s!r}: not a UNIX time")
        for name, v in (("lat", lat), ("lon", lon), ("alt", alt)):
            if not math.isfinite(v):
                raise ValueError(f"{name} = {v!r}: not a finite number")
        return cls(
            sysid=sysid,
            seq=seq,
            time_ms=round(time_s * 1000),
            lat_e7=_clamp(lat * 1e7, _I32),
            lon_e7=_clamp(lon * 1e7, _I32),
            alt_mm=_clamp(alt * 1000, _I32),
            vn_cms=_field("vn", vn * 100, _I16),
            ve_cms=_field("ve", ve * 100, _I16),
            vd_cms=_field("vd", vd * 100, _I16),
            phase=phase,
            epoch=epoch,
            command=command,
            flags=flags,
            team=team,
            heard=heard,
        )

    def encode(self, key: KeyLike) -> bytes:
        """``body || tag``; ValueError if a field is out of its range."""
        _check_range("sysid", self.sysid, 1, 255)
        _check_range("phase", self.phase, 0, MAX_PHASE)
        _check_range("command", int(self.command), 0, max(CommandCode))
        return _seal(
            _STATE, "AgentState", key,
            VERSION, MsgType.STATE, self.sysid, self.phase, self.seq, self.time_ms,
            self.lat_e7, self.lon_e7, self.alt_mm, self.vn_cms, self.ve_cms, self.vd_cms,
            self.epoch, int(self.command), self.flags, self.team, self.heard,
        )  # fmt: skip


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    """An operator command; ``target`` 0 addresses the whole team."""

    sender: int
    code: int
    epoch: int
    seq: int
    time_ms: int
    target: int = 0
    param: int = 0

    def encode(self, key: KeyLike) -> bytes:
        """``body || tag``; ValueError if a field is out of its range."""
        _check_range("sender", self.sender, 1, 255)
        _check_range("code", int(self.code), 1, max(CommandCode))
        return _seal(
            _COMMAND, "OperatorCommand", key,
            VERSION, MsgType.COMMAND, self.sender, int(self.code), self.target,
            self.epoch, self.seq, self.time_ms, self.param,
        )  # fmt: skip


@dataclass(frozen=True, slots=True)
class Ack:
    """An agent's reply to the command (cmd_sender, cmd_seq, epoch)."""

    sysid: int
    code: int
    result: int
    phase: int
    cmd_sender: int
    epoch: int
    agent_epoch: int
    seq: int
    cmd_seq: int
    time_ms: int

    @property
    def sender(self) -> int:
        """The acking agent's sysid."""
        return self.sysid

    def encode(self, key: KeyLike) -> bytes:
        """``body || tag``; ValueError if a field is out of its range."""
        _check_range("sysid", self.sysid, 1, 255)
        _check_range("code", int(self.code), 1, max(CommandCode))
        _check_range("result", int(self.result), 0, max(AckResult))
        _check_range("phase", self.phase, 0, MAX_PHASE)
        return _seal(
            _ACK, "Ack", key,
            VERSION, MsgType.ACK, self.sysid, int(self.code), int(self.result), self.phase,
            self.cmd_sender, self.epoch, self.agent_epoch, self.seq, self.cmd_seq,
            self.time_ms,
        )  # fmt: skip


@dataclass(frozen=True, slots=True)
class Event:
    """A phase change, warning or other notable fact; ``text`` at most 32 UTF-8 bytes."""

    sysid: int
    code: int
    phase: int
    epoch: int
    seq: int
    time_ms: int
    value: int = 0
    text: str = ""

    @property
    def sender(self) -> int:
        """The reporting agent's sysid."""
        return self.sysid

    def encode(self, key: KeyLike) -> bytes:
        """``body || tag``; ValueError if a field is out of range or the text too long."""
        _check_range("sysid", self.sysid, 1, 255)
        _check_range("phase", self.phase, 0, MAX_PHASE)
        raw = self.text.encode("utf-8")
        if len(raw) > TEXT_SIZE or b"\x00" in raw:
            raise ValueError(f"event text must be <= {TEXT_SIZE} UTF-8 bytes without NUL")
        return _seal(
            _EVENT, "Event", key,
            VERSION, MsgType.EVENT, self.sysid, int(self.code), self.phase, self.epoch,
            self.seq, self.time_ms, self.value, raw,
        )  # fmt: skip


class Health(IntFlag):
    """Bits of :attr:`Status.health`."""

    ARMED = 1
    TELEMETRY = 2  # the autopilot's telemetry is fresh (lost for 2 s: cleared)
    POSITION = 4  # the autopilot reports a valid position
    COMMANDING = 8  # the daemon is sending GUIDED setpoints
    ALONE = 16  # every peer lost: flying as a team of one
    DUPLICATE = 32  # another vl-onboard publishes this sysid (the later one stops commanding)


STATUS_UNKNOWN: Final[int] = 0xFFFF  # ``slot_dm`` or ``telemetry_age_ms`` not known
OFFSET_UNKNOWN: Final[int] = -32768  # ``clock_offset_ms``: no peer's clock estimated
MODE_UNKNOWN: Final[int] = 0xFF


@dataclass(frozen=True, slots=True)
class Status:
    """An agent's health for the operator, about once a second (``.../status/<sysid>``).

    What an operator's table needs and the 10 Hz state does not carry: the autopilot's mode
    (ArduPlane custom_mode), armed and link health, airspeed, the distance to the agent's slot
    in the current pattern, and what the agent refused (``rejected``, in the order of
    :data:`protocol.errors.STATUS_REASONS`: its peer link's refusals by reason, then the fields of
    its autopilot's telemetry it refused), saturating at 65535. ``clock_offset_ms`` is the
    largest (in magnitude) of the clock offsets the agent estimated for its peers, peer's
    clock minus its own, saturating at +-32.767 s, and ``clock_peer`` the peer's sysid
    (0: none estimated).
    """

    sysid: int
    seq: int
    time_ms: int
    phase: int
    mode: int = MODE_UNKNOWN
    health: int = 0
    airspeed_cms: int = 0
    slot_dm: int = STATUS_UNKNOWN
    peers: int = 0
    telemetry_age_ms: int = STATUS_UNKNOWN
    rejected: tuple[int, int, int, int, int, int, int] = (0, 0, 0, 0, 0, 0, 0)
    nacks: int = 0
    clock_offset_ms: int = OFFSET_UNKNOWN
    clock_peer: int = 0

    @property
    def sender(self) -> int:
        """The reporting agent's sysid."""
        return self.sysid

    @property
    def airspeed(self) -> float:
        """m/s."""
        return self.airspeed_cms * 0.01

    @property
    def slot_distance(self) -> float | None:
        """Distance to the slot, m (None: not known)."""
        return None if self.slot_dm == STATUS_UNKNOWN else self.slot_dm * 0.1

    @property
    def telemetry_age(self) -> float | None:
        """Age of the last autopilot telemetry, s (None: never heard)."""
        return None if self.telemetry_age_ms == STATUS_UNKNOWN else self.telemetry_age_ms * 1e-3

    @property
    def clock_offset(self) -> float | None:
        """The worst peer clock offset, s (None: no peer's clock estimated)."""
        return None if self.clock_offset_ms == OFFSET_UNKNOWN else self.clock_offset_ms * 1e-3

    def rejected_by_reason(self) -> dict[str, int]:
        """``rejected`` keyed by reason (:data:`protocol.errors.STATUS_REASONS`)."""
        from .errors import STATUS_REASONS

        return dict(zip(STATUS_REASONS, self.rejected, strict=True))

    @classmethod
    def from_si(
        cls, *, sysid: int, seq: int, time_s: float, phase: int, mode: int | None, health: int,
        airspeed: float, slot_distance: float | None, peers: int, telemetry_age: float | None,
        rejected: dict[str, int], nacks: int = 0, clock_offset: float | None = None,
        clock_peer: int = 0,
    ) -> Status:
        """Build from SI values, clamping each to its field (None: unknown).

        Never raises for a value: NaN is "unknown" where the field has that (slot distance,
        telemetry age, mode) and 0 elsewhere; +-inf is the field's bound. Health for the
        operator must get out even when what it reports is broken.
        """
        from .errors import STATUS_REASONS

        u16 = (0, 0xFFFE)
        unknown = STATUS_UNKNOWN
        t_ms = _clamp(time_s * 1000, (0, 2**64 - 1), nan=0)
        return cls(
            sysid=sysid, seq=seq, time_ms=t_ms, phase=phase,
            mode=MODE_UNKNOWN if mode is None else _clamp(mode, (0, 0xFE), nan=MODE_UNKNOWN),
            health=int(health) & 0xFF,
            airspeed_cms=_clamp(airspeed * 100, u16, nan=0),
            slot_dm=unknown if slot_distance is None else _clamp(slot_distance * 10, u16, nan=unknown),
            peers=_clamp(peers, (0, 255), nan=0),
            telemetry_age_ms=unknown if telemetry_age is None else _clamp(telemetry_age * 1000, u16, nan=unknown),
            rejected=tuple(_clamp(rejected.get(r, 0), (0, 0xFFFF), nan=0) for r in STATUS_REASONS),  # type: ignore[arg-type]
            nacks=_clamp(nacks, (0, 0xFFFF), nan=0),
            clock_offset_ms=OFFSET_UNKNOWN if clock_offset is None
            else _clamp(clock_offset * 1000, (-32767, 32767), nan=OFFSET_UNKNOWN),
            clock_peer=0 if clock_offset is None else _clamp(clock_peer, (0, 255), nan=0),
        )  # fmt: skip

    def encode(self, key: KeyLike) -> bytes:
        """``body || tag``; ValueError if a field is out of its range."""
        _check_range("sysid", self.sysid, 1, 255)
        _check_range("phase", self.phase, 0, MAX_PHASE)
        return _seal(
            _STATUS, "Status", key,
            VERSION, MsgType.STATUS, self.sysid, self.phase, self.seq, self.time_ms,
            self.mode, self.health, self.airspeed_cms, self.slot_dm, self.peers,
            self.telemetry_age_ms, *self.rejected, self.nacks, self.clock_offset_ms, self.clock_peer,
        )  # fmt: skip


Message = AgentState | OperatorCommand | Ack | Event | Status


def encode(msg: Message, key: KeyLike) -> bytes:
    """Encode and sign any message (same as ``msg.encode(key)``)."""
    return msg.encode(key)


def decode(data: bytes, key: KeyLike) -> Message:
    """Parse and authenticate one payload.

    Returns an :class:`AgentState`, :class:`OperatorCommand`, :class:`Ack`, :class:`Event` or
    :class:`Status`;
    raises only :class:`CodecError` with reason ``decode`` (wrong version, type, size or a
    field out of range) or ``auth`` (the tag does not verify). The tag is checked before any
    field beyond the three-byte header is interpreted.
    """
    try:
        data = bytes(data)
    except Exception as e:  # memoryview/bytearray/ZBytes-like are fine; anything else is not
        raise CodecError("decode", f"not bytes: {type(data).__name__}") from e
    n = len(data)
    _check(n >= 3 + TAG_SIZE, f"truncated ({n} bytes)")
    _check(data[0] == VERSION, f"unsupported version {data[0]}")
    mtype = data[1]
    size = _SIZES.get(mtype)
    _check(size is not None, f"unknown message type {mtype}")
    _check(n == size, f"type {mtype} must be {size} bytes, got {n}")
    body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
    try:
        signer = as_signer(key)
    except Exception as e:  # a bad key is the caller's bug, but decode promises one error class
        raise CodecError("auth", f"unusable key: {e}") from e
    if not signer.verify(body, tag):
        raise CodecError("auth", "tag does not verify")

    if mtype == MsgType.STATE:
        (_, _, sysid, phase, seq, time_ms, lat, lon, alt, vn, ve, vd, epoch, command,
         flags, team, heard) = _STATE.unpack(body)  # fmt: skip
        _check(sysid != 0, "sysid 0")
        _check(phase <= MAX_PHASE, f"phase {phase}")
        _check(command in CommandCode._value2member_map_, f"command {command}")
        _check(-900_000_000 <= lat <= 900_000_000, f"latitude {lat}")
        _check(-1_800_000_000 <= lon <= 1_800_000_000, f"longitude {lon}")
        return AgentState(sysid, seq, time_ms, lat, lon, alt, vn, ve, vd, phase, epoch,
                          CommandCode(command), flags, team, heard)  # fmt: skip
    if mtype == MsgType.COMMAND:
        _, _, sender, code, target, epoch, seq, time_ms, param = _COMMAND.unpack(body)
        _check(sender != 0, "sender 0")
        _check(code != 0 and code in CommandCode._value2member_map_, f"command code {code}")
        return OperatorCommand(sender, CommandCode(code), epoch, seq, time_ms, target, param)
    if mtype == MsgType.ACK:
        (_, _, sysid, code, result, phase, cmd_sender, epoch, agent_epoch, seq, cmd_seq,
         time_ms) = _ACK.unpack(body)  # fmt: skip
        _check(sysid != 0, "sysid 0")
        _check(code != 0 and code in CommandCode._value2member_map_, f"command code {code}")
        _check(result in AckResult._value2member_map_, f"ack result {result}")
        _check(phase <= MAX_PHASE, f"phase {phase}")
        return Ack(sysid, CommandCode(code), AckResult(result), phase, cmd_sender, epoch,
                   agent_epoch, seq, cmd_seq, time_ms)  # fmt: skip
    if mtype == MsgType.STATUS:
        (_, _, sysid, phase, seq, time_ms, mode, health, airspeed, slot, peers, age, *rest) = _STATUS.unpack(body)
        _check(sysid != 0, "sysid 0")
        _check(phase <= MAX_PHASE, f"phase {phase}")
        return Status(sysid, seq, time_ms, phase, mode, health, airspeed, slot, peers, age,
                      tuple(rest[:7]), rest[7], rest[8], rest[9])  # fmt: skip
    # MsgType.EVENT (the size table admits no other type)
    _, _, sysid, code, phase, epoch, seq, time_ms, value, raw = _EVENT.unpack(body)
    _check(sysid != 0, "sysid 0")
    _check(phase <= MAX_PHASE, f"phase {phase}")
    raw = raw.rstrip(b"\x00")
    _check(b"\x00" not in raw, "NUL inside event text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise CodecError("decode", "event text is not UTF-8") from e
    return Event(sysid, code, phase, epoch, seq, time_ms, value, text)
