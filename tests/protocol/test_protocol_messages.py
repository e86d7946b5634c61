"""Codec: round trips, sizes, and refusal of malformed, forged and corrupted payloads."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (
    STATE_SIZE,
    TAG_SIZE,
    Ack,
    AckResult,
    AgentState,
    CodecError,
    CommandCode,
    Event,
    EventCode,
    OperatorCommand,
    Signer,
    Status,
    decode,
    encode,
)
from protocol.messages import ACK_SIZE, COMMAND_SIZE, EVENT_SIZE, STATUS_SIZE

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))

STATE = AgentState(
    sysid=3, seq=123456, time_ms=1_700_000_000_123, lat_e7=434_000_000, lon_e7=14_000_000,
    alt_mm=215_500, vn_cms=-1520, ve_cms=320, vd_cms=-15, phase=2, epoch=7,
    command=CommandCode.GO, flags=0xBEEF,
)  # fmt: skip
COMMAND = OperatorCommand(sender=255, code=CommandCode.GO, epoch=7, seq=9, time_ms=1_700_000_000_000)
ACK = Ack(
    sysid=3, code=CommandCode.GO, result=AckResult.ACCEPTED, phase=2, cmd_sender=255, epoch=7,
    agent_epoch=7, seq=124, cmd_seq=9, time_ms=1_700_000_000_200,
)  # fmt: skip
EVENT = Event(
    sysid=3, code=EventCode.PHASE_CHANGE, phase=3, epoch=7, seq=125, time_ms=1_700_000_000_300,
    value=-4, text="phase 2 -> 3 (d<30 m) ✓",
)  # fmt: skip
STATUS = Status(
    sysid=3, seq=126, time_ms=1_700_000_000_400, phase=1, mode=15, health=0b1011, airspeed_cms=1530,
    slot_dm=42, peers=2, telemetry_age_ms=110, rejected=(1, 2, 3, 4, 5, 6, 8), nacks=7,
)  # fmt: skip
ALL = [STATE, COMMAND, ACK, EVENT, STATUS]


@pytest.mark.parametrize("msg", ALL, ids=lambda m: type(m).__name__)
def test_round_trip(msg: object) -> None:
    data = encode(msg, KEY)  # type: ignore[arg-type]
    assert decode(data, KEY) == msg
    assert decode(data, Signer(KEY)) == msg  # a reusable signer gives the same result


def test_sizes() -> None:
    assert STATE_SIZE <= 64, "docs/design.md: a state fits in 64 bytes with its tag"
    assert len(STATE.encode(KEY)) == STATE_SIZE == 63  # version 2: team and heard masks
    assert len(COMMAND.encode(KEY)) == COMMAND_SIZE
    assert len(ACK.encode(KEY)) == ACK_SIZE
    assert len(EVENT.encode(KEY)) == EVENT_SIZE
    assert len(STATUS.encode(KEY)) == STATUS_SIZE <= 64
    assert TAG_SIZE == 16


def test_state_si_helpers() -> None:
    s = AgentState.from_si(
        sysid=1, seq=1, time_s=1_700_000_000.1234, lat=43.56789012, lon=-1.2345678, alt=150.25,
        vn=15.2, ve=-3.21, vd=999.0, phase=1,
    )  # fmt: skip
    assert s.time_ms == 1_700_000_000_123
    assert s.lat == pytest.approx(43.56789012, abs=1e-7)
    assert s.lon == pytest.approx(-1.2345678, abs=1e-7)
    assert s.alt == pytest.approx(150.25)
    assert s.vel_ned[:2] == pytest.approx((15.2, -3.21))
    assert s.vd_cms == 32767  # clamped to int16, not wrapped
    assert decode(s.encode(KEY), KEY) == s


def test_extreme_field_values_round_trip() -> None:
    s = AgentState(255, 2**32 - 1, 2**64 - 1, -900_000_000, 1_800_000_000, -(2**31), -32768,
                   32767, 0, 4, 0xFFFF, CommandCode.ABORT_RTL, 0xFFFF)  # fmt: skip
    assert decode(s.encode(KEY), KEY) == s
    e = Event(1, 255, 0, 0, 0, 0, 0, "x" * 32)
    assert decode(e.encode(KEY), KEY) == e


@pytest.mark.parametrize(
    "bad",
    [
        AgentState(0, 1, 1, 0, 0, 0, 0, 0, 0, 1),  # sysid 0
        AgentState(1, 1, 1, 0, 0, 0, 0, 0, 0, 5),  # phase 5
        AgentState(1, 1, 1, 0, 0, 0, 40000, 0, 0, 1),  # vn beyond int16
        AgentState(1, -1, 1, 0, 0, 0, 0, 0, 0, 1),  # negative seq
        Event(1, 1, 1, 1, 1, 1, 0, "y" * 33),  # text too long
    ],
)
def test_encode_refuses_out_of_range(bad: object) -> None:
    with pytest.raises(ValueError):
        bad.encode(KEY)  # type: ignore[attr-defined]


def _reason(data: bytes, key: bytes = KEY) -> str:
    with pytest.raises(CodecError) as ei:
        decode(data, key)
    return ei.value.reason


def _resign(body: bytes) -> bytes:
    """A body signed with the right key: lets us test field validation behind the tag."""
    return body + Signer(KEY).tag(body)


def test_refusals_and_their_reasons() -> None:
    good = STATE.encode(KEY)
    assert _reason(b"") == "decode"
    assert _reason(good[:-1]) == "decode"  # truncated
    assert _reason(good + b"\x00") == "decode"  # oversized
    assert _reason(b"\x03" + good[1:]) == "decode"  # unknown version
    assert _reason(b"\x01" + good[1:]) == "decode"  # version 1 (a state without the masks)
    assert _reason(good[:1] + b"\x09" + good[2:]) == "decode"  # unknown type
    assert _reason(good, OTHER_KEY) == "auth"  # wrong key
    flipped = bytearray(good)
    flipped[10] ^= 0x04
    assert _reason(bytes(flipped)) == "auth"  # a flipped bit in the body
    flipped = bytearray(good)
    flipped[-1] ^= 0x80
    assert _reason(bytes(flipped)) == "auth"  # a flipped bit in the tag
    body = bytearray(good[:-TAG_SIZE])
    body[3] = 9  # phase 9, correctly signed: a bug on the sender's side, still refused
    assert _reason(_resign(bytes(body))) == "decode"
    body = bytearray(COMMAND.encode(KEY)[:-TAG_SIZE])
    body[3] = 77  # unknown command code
    assert _reason(_resign(bytes(body))) == "decode"
    body = bytearray(EVENT.encode(KEY)[:-TAG_SIZE])
    body[-32:] = b"\xff" * 32  # not UTF-8
    assert _reason(_resign(bytes(body))) == "decode"


def test_decode_accepts_bytes_like_and_refuses_others() -> None:
    good = STATE.encode(KEY)
    assert decode(bytearray(good), KEY) == STATE
    assert decode(memoryview(good), KEY) == STATE
    assert _reason(None) == "decode"  # type: ignore[arg-type]
    assert _reason(12) == "decode"  # type: ignore[arg-type]
    assert _reason(good, b"short") == "auth"  # an unusable key still only raises CodecError


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_random_bytes(data: bytes) -> None:
    try:
        decode(data, KEY)
    except CodecError as e:
        assert e.reason in ("decode", "auth")


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from([m.encode(KEY) for m in ALL]),
    st.lists(st.tuples(st.integers(0, 80), st.integers(0, 7)), min_size=1, max_size=4),
    st.integers(-3, 3),
)
def test_fuzz_mutated_messages(good: bytes, flips: list[tuple[int, int]], resize: int) -> None:
    """Bit flips and truncation/extension of valid messages: refused, never a crash."""
    data = bytearray(good)
    for pos, bit in flips:
        if pos < len(data):
            data[pos] ^= 1 << bit
    if resize < 0:
        data = data[:resize]
    else:
        data += b"\x00" * resize
    if bytes(data) == good:
        return
    with pytest.raises(CodecError) as ei:
        decode(bytes(data), KEY)
    assert ei.value.reason in ("decode", "auth")


_BODY_SIZES = {1: STATE_SIZE, 2: COMMAND_SIZE, 3: ACK_SIZE, 4: EVENT_SIZE, 5: STATUS_SIZE}


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(_BODY_SIZES)), st.data())
def test_fuzz_signed_garbage(mtype: int, data: st.DataObject) -> None:
    """Random fields behind a valid tag (what a buggy key holder sends): only CodecError."""
    n = _BODY_SIZES[mtype] - TAG_SIZE - 2
    rest = data.draw(st.binary(min_size=n, max_size=n))
    try:
        msg = decode(_resign(bytes([1, mtype]) + rest), KEY)
    except CodecError as e:
        assert e.reason == "decode"  # the tag is right, so only field validation can fail
    else:
        assert decode(msg.encode(KEY), KEY) == msg  # whatever decodes, re-encodes identically


def test_status_from_si_clamps_and_keeps_unknowns() -> None:
    s = Status.from_si(
        sysid=2, seq=1, time_s=1.7e9, phase=4, mode=None, health=0, airspeed=-3.0, slot_distance=None,
        peers=999, telemetry_age=120.0, rejected={"auth": 70_000, "replay": 3, "telemetry": 12},
    )
    assert s.mode == 0xFF and s.slot_distance is None and s.airspeed == 0.0
    assert s.peers == 255 and s.telemetry_age == pytest.approx(65.534)
    assert s.rejected_by_reason()["auth"] == 0xFFFF and s.rejected_by_reason()["replay"] == 3
    assert s.rejected_by_reason()["telemetry"] == 12 and s.rejected[-1] == 12  # the autopilot's, last
    assert decode(s.encode(KEY), KEY) == s


def test_status_from_non_finite_values_never_raises() -> None:
    import math

    from protocol.messages import STATUS_UNKNOWN, Status, decode

    key = bytes(range(32))
    for v in (math.inf, -math.inf, math.nan, 1e300):
        st = Status.from_si(sysid=1, seq=1, time_s=1.7e9, phase=2, mode=15, health=3, airspeed=v,
                            slot_distance=v, peers=3, telemetry_age=v, rejected={"auth": v}, nacks=0)
        back = decode(st.encode(key), key)
        assert 0 <= back.airspeed_cms <= 0xFFFE
        if math.isnan(v):
            assert back.airspeed_cms == 0 and back.slot_dm == STATUS_UNKNOWN and back.telemetry_age_ms == STATUS_UNKNOWN
        elif v > 0:
            assert back.airspeed_cms == 0xFFFE and back.slot_dm == 0xFFFE
    st = Status.from_si(sysid=1, seq=1, time_s=math.nan, phase=0, mode=math.nan, health=0, airspeed=0.0,
                        slot_distance=None, peers=math.inf, telemetry_age=None, rejected={}, nacks=math.inf)
    assert st.time_ms == 0 and st.peers == 255 and st.nacks == 0xFFFF


def test_agent_state_refuses_non_finite_positions_by_name() -> None:
    import math

    import pytest

    from protocol.messages import AgentState

    base = dict(sysid=1, seq=1, time_s=1.7e9, lat=43.5, lon=1.4, alt=200.0, vn=1.0, ve=2.0, vd=0.0, phase=1)
    for name in ("lat", "lon", "alt", "time_s", "vn"):
        with pytest.raises(ValueError, match=name):
            AgentState.from_si(**{**base, name: math.nan})
    st = AgentState.from_si(**{**base, "ve": math.inf, "vd": -math.inf})
    assert (st.ve_cms, st.vd_cms) == (32767, -32768)
