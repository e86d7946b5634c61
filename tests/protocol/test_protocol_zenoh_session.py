"""Zenoh configuration: the loopback default and the passed-through file."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from protocol.errors import LinkError
from protocol.shared.zenoh_session import (
    ZenohSettings,
    loopback_endpoint,
    loopback_settings,
    make_config,
)


def test_default_is_loopback_without_multicast() -> None:
    s = loopback_settings(2, {1, 2, 3}, base_port=20000)
    assert s.listen == ("tcp/127.0.0.1:20002",)
    assert s.connect == ("tcp/127.0.0.1:20001", "tcp/127.0.0.1:20003")
    conf = make_config(s)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:20002"]
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False  # bench/hostile.py's memory
    assert loopback_endpoint(7) == "tcp/127.0.0.1:17407"
    assert loopback_settings(None, {1}).listen == ()  # a GCS only connects


def test_file_passed_through_with_overrides(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text("""{
      // JSON5: comments and trailing commas are fine
      mode: "client",
      connect: { endpoints: ["tcp/127.0.0.1:7447"] },
      scouting: { multicast: { enabled: false } },
      transport: { auth: { usrpwd: { user: "uav1", password: "secret" } }, shared_memory: { enabled: true } },
    }""")
    conf = make_config(ZenohSettings(config_file=str(f)))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False  # forced off, even so
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "uav1"
    conf = make_config(ZenohSettings(config_file=str(f), mode="peer",
                                     listen=("tcp/127.0.0.1:7999",)))  # fmt: skip
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]


def test_bad_configs(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match="no such file"):
        make_config(ZenohSettings(config_file=str(tmp_path / "nope.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(LinkError):
        make_config(ZenohSettings(config_file=str(bad)))
    with pytest.raises(LinkError):
        make_config(ZenohSettings(mode="sideways"))


@pytest.mark.parametrize(("text", "words"), [
    ("{ mode: ", ("expected", "line 1, column 9")),
    ('{ mode: "sideways" }', ("unknown variant `sideways`", "line 1, column 9")),
    ("{ foo: 1 }", ("unknown field `foo`",)),
    ('{ listen: { endpoints: ["tcp/127.0.0.1:notaport"] } }', ("invalid port",)),
    ('{ connect: { endpoints: ["bogus/1.2.3.4:7447"] } }', ("bogus",)),
    ('{ connect: { endpoints: ["tcp/127.0.0.1:99999"] } }', ("invalid port",)),
    ('{ listen: { endpoints: ["tcp/no-such-host.invalid:7447"] } }', ("no-such-host",)),
])
def test_zenoh_errors_are_one_line_without_rust_paths(tmp_path: Path, text: str, words: tuple[str, ...]) -> None:
    from protocol.shared.zenoh_session import preflight

    f = tmp_path / "z.json5"
    f.write_text(text)
    with pytest.raises(LinkError) as info:
        preflight(ZenohSettings(config_file=str(f)))
    msg = str(info.value)
    assert "\n" not in msg and ".rs" not in msg and "cargo" not in msg and "^" not in msg, msg
    for w in words:
        assert w in msg, msg
    assert info.value.__cause__ is None  # nothing for a traceback to show


def test_preflight_is_not_seen_on_the_network(tmp_path: Path) -> None:
    # A peer that would connect to the daemon's endpoint finds nobody there during the pre-flight.
    import socket

    from protocol.shared.zenoh_session import loopback_config_text, preflight
    from sitl.ports import free_ports

    port, other = free_ports(2)
    f = tmp_path / "z.json5"
    with socket.socket() as peer:  # the endpoint we are told to connect to: it must not be dialled
        peer.bind(("127.0.0.1", other))
        peer.listen()
        peer.settimeout(0.5)
        f.write_text(loopback_config_text([f"tcp/127.0.0.1:{port}"], [f"tcp/127.0.0.1:{other}"]))
        preflight(ZenohSettings(config_file=str(f)))
        with pytest.raises(TimeoutError):
            peer.accept()


def test_preflight_finds_a_taken_port_and_leaves_a_free_one_free(tmp_path: Path) -> None:
    import socket

    from protocol.shared.zenoh_session import loopback_config_text, open_session, preflight
    from sitl.ports import free_ports

    port = free_ports(1)[0]
    f = tmp_path / "z.json5"
    f.write_text(loopback_config_text([f"tcp/127.0.0.1:{port}"], []))
    s = ZenohSettings(config_file=str(f))
    preflight(s)
    open_session(s).close()  # the pre-flight's listener is gone: the daemon can take the port
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        with pytest.raises(LinkError, match="Address already in use") as info:
            preflight(s)
    assert ".rs" not in str(info.value)


def test_error_text_of_plain_and_odd_errors() -> None:
    from protocol.shared.zenoh_session import zenoh_error_text

    assert zenoh_error_text(ValueError("plain")) == "plain"
    assert zenoh_error_text("x at /root/.cargo/a/lib.rs:12.") == "x"
    assert zenoh_error_text(RuntimeError("")) == "RuntimeError"


@pytest.mark.integration
def test_zenoh_drops_payloads_above_max_payload_before_python() -> None:
    """The low-pass filter every session gets: a 1 MB put never reaches a callback, one of
    MAX_PAYLOAD bytes does (the receivers' own size checks refuse it, counted)."""
    import zenoh

    from protocol.shared.zenoh_session import MAX_PAYLOAD, open_session
    from sitl.ports import free_ports

    ep = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    sizes: list[int] = []
    done = threading.Event()

    def on(sample: object) -> None:
        n = len(sample.payload)  # type: ignore[attr-defined]
        sizes.append(n)
        if n == 1:
            done.set()

    block = zenoh.CongestionControl.BLOCK
    with open_session(ZenohSettings(listen=(ep,))) as rx, open_session(ZenohSettings(connect=(ep,))) as tx:
        sub = rx.declare_subscriber("vlswarm/t/state/*", on)
        deadline = time.monotonic() + 10
        while not sizes and time.monotonic() < deadline:  # the route is up once a probe arrives
            tx.put("vlswarm/t/state/1", b"xx", congestion_control=block)
            done.wait(0.05)
        for n in (MAX_PAYLOAD + 1, 1_000_000, MAX_PAYLOAD, 1):  # 1 last: the control
            tx.put("vlswarm/t/state/1", bytes(n), congestion_control=block)
        assert done.wait(10)
        sub.undeclare()
    assert [n for n in sizes if n != 2] == [MAX_PAYLOAD, 1]
