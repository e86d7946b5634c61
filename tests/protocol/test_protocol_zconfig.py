"""Zenoh configuration: the loopback default and the passed-through file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from protocol.errors import LinkError
from protocol.zconfig import (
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
    assert loopback_endpoint(7) == "tcp/127.0.0.1:17407"
    assert loopback_settings(None, {1}).listen == ()  # a GCS only connects


def test_file_passed_through_with_overrides(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text("""{
      // JSON5: comments and trailing commas are fine
      mode: "client",
      connect: { endpoints: ["tcp/127.0.0.1:7447"] },
      scouting: { multicast: { enabled: false } },
      transport: { auth: { usrpwd: { user: "uav1", password: "secret" } } },
    }""")
    conf = make_config(ZenohSettings(config_file=str(f)))
    assert json.loads(conf.get_json("mode")) == "client"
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
