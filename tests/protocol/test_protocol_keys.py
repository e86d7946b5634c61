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
    urlsafe = base64.urlsafe_b64encode(b"\xfb\xff" * 16).decode().rstrip("=")
    assert load_key(env={ENV_VAR: urlsafe}) == b"\xfb\xff" * 16


def test_file_wins_over_env(tmp_path: Path) -> None:
    p = tmp_path / "k"
    write_key_file(p, RAW)
    assert load_key(p, env={ENV_VAR: "11" * 32}) == RAW


def test_raw_binary_file(tmp_path: Path) -> None:
    p = tmp_path / "k"
    fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"\xff" * 32)
    os.close(fd)
    assert load_key_file(p) == b"\xff" * 32


@pytest.mark.parametrize("text", ["", "zz", "00" * 8, "not base64 !!", "YWJj"])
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
