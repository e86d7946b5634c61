"""Swarm keys (file permissions, env var, formats) and the key space."""

from __future__ import annotations

import base64
import os
import stat
from pathlib import Path

import pytest

from protocol import keys, keyspace
from protocol.errors import KeyspaceError, SwarmKeyError
from protocol.keys import ENV_VAR, load_key, load_key_file, parse_key, write_key_file

RAW = bytes(range(32))


def test_write_then_load(tmp_path: Path) -> None:
    p = tmp_path / "swarm.key"
    k = write_key_file(p)
    assert len(k) == 32
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert load_key(p) == k
    with pytest.raises(SwarmKeyError):
        write_key_file(p)  # never overwrites a key in use
    assert load_key(p) == k


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o620, 0o660])
def test_file_readable_by_others_refused(tmp_path: Path, mode: int) -> None:
    p = tmp_path / "k"
    p.write_text(RAW.hex())
    os.chmod(p, mode)
    with pytest.raises(SwarmKeyError, match="too open"):
        load_key_file(p)
    os.chmod(p, 0o400)
    assert load_key_file(p) == RAW


def test_missing_file_and_missing_key(tmp_path: Path) -> None:
    with pytest.raises(SwarmKeyError):
        load_key_file(tmp_path / "nope")
    with pytest.raises(SwarmKeyError, match="no swarm key"):
        load_key(env={})


def test_env_hex_and_base64() -> None:
    assert load_key(env={ENV_VAR: RAW.hex()}) == RAW
    assert load_key(env={ENV_VAR: base64.b64encode(RAW).decode()}) == RAW
    urlsafe_key = bytes(range(0xE0, 0x100))  # base64 of these bytes has '-' and '_'
    urlsafe = base64.urlsafe_b64encode(urlsafe_key).decode().rstrip("=")
    assert "-" in urlsafe or "_" in urlsafe
    assert load_key(env={ENV_VAR: urlsafe}) == urlsafe_key


def test_file_wins_over_env(tmp_path: Path) -> None:
    p = tmp_path / "k"
    write_key_file(p, RAW)
    assert load_key(p, env={ENV_VAR: "11" * 32}) == RAW


def test_raw_binary_file(tmp_path: Path) -> None:
    p = tmp_path / "k"
    raw = bytes(range(0xC0, 0xE0))
    fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, raw)
    os.close(fd)
    assert load_key_file(p) == raw


@pytest.mark.parametrize(("key", "why"), [
    (b"\x00" * 32, "every byte is 0x00"),
    (b"\xff" * 32, "every byte is 0xff"),
    (b"u" * 32, "every byte is 0x75"),
    (b"\x01\x02" * 16, "2-byte pattern"),
    (b"abcdefgh" * 4, "8-byte pattern"),
    (bytes([1, 2, 3, 4, 5, 6, 7] * 4 + [7, 6, 5, 4]), "only 7 distinct"),
])
def test_weak_keys_are_refused_from_every_source(tmp_path: Path, key: bytes, why: str) -> None:
    for text in (key.hex(), base64.b64encode(key).decode()):
        with pytest.raises(SwarmKeyError, match=why):
            parse_key(text)
        with pytest.raises(SwarmKeyError, match=why):
            load_key(env={ENV_VAR: text})
    p = tmp_path / "k"
    fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, key)  # raw, 32 bytes (ASCII ones read as base64 text: weak all the same)
    os.close(fd)
    with pytest.raises(SwarmKeyError, match="weak key") as info:
        load_key_file(p)
    assert str(p) in str(info.value)
    with pytest.raises(SwarmKeyError, match=why):
        write_key_file(tmp_path / "new", key)
    assert not (tmp_path / "new").exists()


def test_text_file_of_a_weak_key_is_not_taken_as_raw_bytes(tmp_path: Path) -> None:
    # 32 hex digits of zeros: before, refused as a 16-byte key, it fell back to 32 raw '0' bytes.
    p = tmp_path / "k"
    fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"0" * 32)
    os.close(fd)
    with pytest.raises(SwarmKeyError, match="weak key"):
        load_key_file(p)


def test_generated_and_demo_keys_pass_the_strength_check() -> None:
    for _ in range(200):
        assert keys.check_key_strength(keys.generate_key())
    assert keys.check_key_strength(keys.insecure_key())


@pytest.mark.parametrize("text", ["", "zz", "00" * 8, "not base64 !!", "YWJj", "00" * 32, "  \n"])
def test_bad_keys_refused(text: str) -> None:
    with pytest.raises(SwarmKeyError):
        parse_key(text)


def test_insecure_key_warns(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING"):
        k = keys.insecure_key()
    assert len(k) >= 16 and "INSECURE" in caplog.text


def test_keyspace() -> None:
    assert keyspace.state_key("alpha", 3) == "vlswarm/alpha/state/3"
    assert keyspace.alive_key("alpha", 3) == "vlswarm/alpha/alive/3"
    assert keyspace.cmd_key("alpha") == "vlswarm/alpha/cmd"
    assert keyspace.ack_key("alpha", 3) == "vlswarm/alpha/ack/3"
    assert keyspace.event_key("alpha", 3) == "vlswarm/alpha/event/3"
    assert keyspace.state_all("alpha") == "vlswarm/alpha/state/*"
    assert keyspace.sysid_of("vlswarm/alpha/state/42") == 42
    for bad in ["", "a/b", "a*", "$x", "x" * 65]:
        with pytest.raises(KeyspaceError):
            keyspace.state_key(bad, 1)
    for bad_id in (0, 256):
        with pytest.raises(KeyspaceError):
            keyspace.state_key("a", bad_id)
    with pytest.raises(KeyspaceError):
        keyspace.sysid_of("vlswarm/alpha/cmd")


def test_resolve_key_refuses_unless_insecure(tmp_path: Path) -> None:
    with pytest.raises(SwarmKeyError):
        keys.resolve_key(env={})
    assert keys.resolve_key(env={}, insecure=True) == keys.insecure_key()
    assert keys.resolve_key(env={ENV_VAR: RAW.hex()}, insecure=True) == RAW
    p = tmp_path / "k"
    p.write_text(RAW.hex())
    os.chmod(p, 0o644)
    with pytest.raises(SwarmKeyError):  # a bad key file is never downgraded to insecure
        keys.resolve_key(p, insecure=True, env={})
