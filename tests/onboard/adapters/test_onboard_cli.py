"""``vl-onboard`` refuses what the operator got wrong before a byte goes to the autopilot.

Each case runs the real daemon process against a stub vehicle that is listening, and checks
three things: the exit status (2 for bad input, 1 for an autopilot that cannot be reached or is
the wrong one), exactly one line on stderr naming the problem (no traceback), and that the stub
saw nothing from the daemon: no connection for what is refused at start-up, no MAVLink message
at all for an autopilot that is refused once heard. The cases found by fuzzing (``LATE_CASES``)
run against a plain TCP listener instead, which counts connections and bytes: zero of each.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import PAPER, ROOT, wait_until

from protocol.ardupilot import PlaneMode
from protocol.keys import write_key_file
from sitl.mavlink_server import Swarm, SwarmThread, start_in_thread
from sitl.ports import free_ports

pytestmark = pytest.mark.integration

MISSION = PAPER


@pytest.fixture(scope="module")
def stub() -> Iterator[SwarmThread]:
    # Four vehicles: sysid 4 is outside paper.toml's team [1, 2, 3].
    base = free_ports(4, step=10)[0]
    h = start_in_thread(Swarm(4, base_port=base, speedup=10.0))
    try:
        yield h
    finally:
        h.stop()


def url(h: SwarmThread, sysid: int = 1) -> str:
    return f"tcp:127.0.0.1:{h.swarm.vehicle(sysid).port}"


def env_without_key() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "VLSWARM_KEY"}
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_daemon(args: list[str], env: dict[str, str] | None = None,
               timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "onboard.adapters.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env or env_without_key())


LOG_RECORD = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO) ")


def assert_refused(r: subprocess.CompletedProcess, status: int, *words: str) -> None:
    # Once connected the daemon logs its progress (INFO); the refusal is the one other line.
    lines = [ln for ln in r.stderr.strip().splitlines() if not LOG_RECORD.match(ln)]
    assert r.returncode == status, r.stderr
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    assert r.stdout == "", r.stdout  # nothing printed behind the operator's back (pymavlink retries)
    for w in words:
        assert w in lines[0], lines[0]


def snapshot(h: SwarmThread, sysid: int = 1) -> tuple:
    v = h.swarm.vehicle(sysid)
    return h.call(lambda: (v.stats.connections, v.stats.received, v.ap.armed, int(v.ap.mode)))


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    p = tmp_path / "swarm.key"
    write_key_file(p)
    return p


def broken_mission(tmp_path: Path, *changes: tuple[str, str]) -> Path:
    text = MISSION.read_text()
    for old, new in changes or (("R0 = 60.0", "R0 = -60.0"),):
        assert old in text
        text = text.replace(old, new, 1)
    p = tmp_path / "broken.toml"
    p.write_text(text)
    return p


def weak_key(tmp_path: Path) -> Path:
    p = tmp_path / "zero.key"
    write_key_file(p, bytes(range(32)))  # write_key_file refuses a weak key: write one by hand
    p.write_text("00" * 32 + "\n")
    return p


def zenoh_file(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "z.json5"
    p.write_text(text)
    return p


def _m(tmp: Path, key: Path, u: str, *changes: tuple[str, str]) -> list[str]:
    return ["--mission", str(broken_mission(tmp, *changes)), "--mavlink", u, "--key-file", str(key)]


def _z(tmp: Path, key: Path, u: str, text: str) -> list[str]:
    return ["--mission", str(MISSION), "--mavlink", u, "--key-file", str(key),
            "--zenoh-config", str(zenoh_file(tmp, text))]


CASES = {
    # name: (args after the fixture's, expected status, words of the message)
    "missing mission": (lambda tmp, key, u: ["--mission", str(tmp / "nope.toml"), "--mavlink", u,
                                             "--key-file", str(key)], 2, ("nope.toml",)),
    "mission error": (lambda tmp, key, u: ["--mission", str(broken_mission(tmp)), "--mavlink", u,
                                           "--key-file", str(key)], 2, ("waiting.R0", "-60")),
    "http url": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", "http://x", "--key-file", str(key)],
                 2, ("--mavlink", "tcp:HOST:PORT")),
    "url without port": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", "tcp:host",
                                              "--key-file", str(key)], 2, ("--mavlink",)),
    "sysid not in team": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u, "--sysid", "7",
                                               "--key-file", str(key)], 2, ("--sysid 7", "team")),
    "no key": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u], 2, ("no swarm key", "--insecure")),
    "missing zenoh config": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u, "--key-file", str(key),
                                                  "--zenoh-config", str(tmp / "nope.json5")], 2, ("--zenoh-config",)),
}

# Found by fuzzing: each of these once went through to the autopilot (HEARTBEATs, stream
# requests, PARAM_SET TKOFF_ALT) before being refused, or was not refused at all.
LATE_CASES = {
    "team name with a colon": (lambda tmp, key, u: _m(tmp, key, u, ('name = "paper"', 'name = "alpha:1"')),
                               2, ("team.name", "'alpha:1'")),
    "malformed zenoh config": (lambda tmp, key, u: _z(tmp, key, u, "{ mode: "), 2,
                               ("--zenoh-config", "line 1, column 9")),
    "zenoh mode unknown": (lambda tmp, key, u: _z(tmp, key, u, '{ mode: "sideways" }'), 2, ("sideways",)),
    "zenoh endpoint bad": (lambda tmp, key, u: _z(tmp, key, u, '{ listen: { endpoints: ["tcp/127.0.0.1:x"] } }'),
                           2, ("--zenoh-config", "invalid port")),
    "all-zero key": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u, "--key-file",
                                          str(weak_key(tmp))], 2, ("weak key", "0x00")),
    "telemetry failsafe off": (lambda tmp, key, u: _m(tmp, key, u,
                                                      ("[autopilot]\n", "[autopilot]\ntelemetry_timeout = 1e9\n")),
                               2, ("autopilot.telemetry_timeout", "1e+09")),
    "wp0 at lat 0 lon 0": (lambda tmp, key, u: _m(tmp, key, u, ("wp0 = { east = 0.0, north = 140.0 }",
                                                              "wp0 = { lat = 0.0, lon = 0.0 }")),
                           2, ("waiting.wp0", "km from the origin")),
    "one layer, d0 = 1": (lambda tmp, key, u: _m(tmp, key, u, ("d0 = 30.0", "d0 = 1.0"), ("step = 20.0", "step = 0.0")),
                          2, ("formation.d0 = 1", "min_separation")),
    "removed key": (lambda tmp, key, u: _m(tmp, key, u, ("[wind]", "[peers]\nrate_hz = 10.0\n[wind]")), 2,
                    ("peers.rate_hz", "no longer used")),
    # The loader's warnings (origin 0, 0; a 10 s peer timeout) are not printed for a mission it refuses.
    "warnings, then a refusal": (lambda tmp, key, u: _m(tmp, key, u, ("lat = 43.5637", "lat = 0.0"),
                                                        ("lon = 1.4800", "lon = 0.0"),
                                                        ("[wind]", "[peers]\ntimeout = 10.0\n[wind]"),
                                                        ("K_r = 0.15", "K_r = 11.0")),
                                 2, ("gains.K_r = 11", "above 10")),
    "mission area": (lambda tmp, key, u: _m(tmp, key, u, ("wp0 = { east = 0.0, north = 140.0 }",
                                                          "wp0 = { east = -49900.0, north = 0.0 }")),
                     2, ("waiting.wp0", "50.8 km", "at most 50 km")),
    "connect timeout nan": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u, "--key-file", str(key),
                                                 "--connect-timeout", "nan"], 2, ("--connect-timeout",)),
    "sysid 0": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u, "--sysid", "0",
                                     "--key-file", str(key)], 2, ("--sysid",)),
    "sysid arabic two": (lambda tmp, key, u: ["--mission", str(MISSION), "--mavlink", u, "--sysid", "\u0662",
                                              "--key-file", str(key)], 2, ("--sysid",)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_refused_before_connecting(case: str, stub: SwarmThread, tmp_path: Path, key_file: Path) -> None:
    make, status, words = CASES[case]
    before = snapshot(stub)
    r = run_daemon(make(tmp_path, key_file, url(stub)))
    assert_refused(r, status, *words)
    after = snapshot(stub)
    assert after == before  # no connection, no message; still disarmed, mode unchanged
    assert after[2] is False and after[3] == PlaneMode.MANUAL


class Listener:
    """A plain TCP listener standing for the autopilot: counts connections and bytes received."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.port = self.sock.getsockname()[1]
        self.connections = 0
        self.received = 0
        self._stop = False
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self.sock.settimeout(0.1)
        while not self._stop:
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, OSError):
                continue
            self.connections += 1
            conn.settimeout(0.1)
            with conn:
                while not self._stop:
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    self.received += len(data)

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)
        self.sock.close()


@pytest.fixture
def listener() -> Iterator[Listener]:
    h = Listener()
    try:
        yield h
    finally:
        h.close()


@pytest.mark.parametrize("case", list(LATE_CASES))
def test_bad_input_is_refused_before_the_first_byte(case: str, listener: Listener, tmp_path: Path,
                                                    key_file: Path) -> None:
    make, status, words = LATE_CASES[case]
    r = run_daemon(make(tmp_path, key_file, f"tcp:127.0.0.1:{listener.port}"))
    assert_refused(r, status, *words)
    assert ".rs" not in r.stderr and "cargo" not in r.stderr
    assert (listener.connections, listener.received) == (0, 0)


def test_a_good_zenoh_config_passes_the_preflight_and_the_daemon_connects(listener: Listener, tmp_path: Path,
                                                                          key_file: Path) -> None:
    # The control for the cases above: with everything right, the listener does hear the daemon
    # (and, as it answers nothing, the daemon gives up on the heartbeat at its timeout).
    from protocol.shared.zenoh_session import loopback_config_text

    port = free_ports(1)[0]
    z = zenoh_file(tmp_path, loopback_config_text([f"tcp/127.0.0.1:{port}"], []))
    r = run_daemon(["--mission", str(MISSION), "--mavlink", f"tcp:127.0.0.1:{listener.port}", "--key-file",
                    str(key_file), "--zenoh-config", str(z), "--connect-timeout", "2"])
    assert_refused(r, 1, "no autopilot heartbeat")
    assert listener.connections == 1 and listener.received == 0  # connected; silent to a silent peer


def test_group_readable_key_file_is_refused(stub: SwarmThread, key_file: Path) -> None:
    key_file.chmod(0o640)
    before = snapshot(stub)
    r = run_daemon(["--mission", str(MISSION), "--mavlink", url(stub), "--key-file", str(key_file)])
    assert_refused(r, 2, str(key_file), "too open", "chmod 600")
    assert snapshot(stub) == before


def test_bad_key_in_environment_is_refused_even_with_insecure(stub: SwarmThread) -> None:
    before = snapshot(stub)
    env = dict(env_without_key(), VLSWARM_KEY="not a key!")
    r = run_daemon(["--mission", str(MISSION), "--mavlink", url(stub), "--insecure"], env=env)
    assert_refused(r, 2, "key")  # a typo must not silently downgrade to the public demo key
    assert snapshot(stub) == before


def test_autopilot_outside_the_team_is_refused_without_a_word_sent(stub: SwarmThread, key_file: Path) -> None:
    before = snapshot(stub, 4)
    r = run_daemon(["--mission", str(MISSION), "--mavlink", url(stub, 4), "--key-file", str(key_file),
                    "--connect-timeout", "10"])
    assert_refused(r, 1, "autopilot sysid 4", "team.sysids [1, 2, 3]")
    v = stub.swarm.vehicle(4)
    wait_until(lambda: stub.call(lambda: len(v.clients)) == 0, 5, "the daemon's connection closed")
    conns, received, armed, mode = snapshot(stub, 4)
    assert conns == before[0] + 1  # it listened...
    assert received == before[1]  # ...and said nothing: not even a heartbeat to arm the GCS failsafe
    assert (armed, mode) == (False, PlaneMode.MANUAL)


def test_no_autopilot_gives_up_at_the_connect_timeout(tmp_path: Path, key_file: Path) -> None:
    port = free_ports(1)[0]  # nobody listens
    args = ["--mission", str(MISSION), "--mavlink", f"tcp:127.0.0.1:{port}", "--key-file", str(key_file)]
    # The same process refusing at once: what starting Python and the imports cost here.
    t0 = time.monotonic()
    assert_refused(run_daemon([*args, "--zenoh-config", str(tmp_path / "nope.json5")]), 2)
    startup = time.monotonic() - t0
    timeout = 3.0
    t0 = time.monotonic()
    r = run_daemon([*args, "--connect-timeout", str(timeout)])
    waited = time.monotonic() - t0 - startup
    assert_refused(r, 1, "cannot connect", f"127.0.0.1:{port}")
    assert timeout - 0.5 <= waited <= timeout + 1.0, f"gave up after {waited:.2f} s (+{startup:.2f} s start-up)"


def test_an_autopilot_without_the_gcs_failsafe_is_refused_before_anything_changes_it(
        stub: SwarmThread, key_file: Path) -> None:
    """ArduPlane's defaults (FS_GCS_ENABL 0, the stub's too): a dead daemon would be a fly-away.

    The daemon reads the parameters and stops: status 2, one line naming FS_GCS_ENABL and what
    to set, and the stub got nothing but heartbeats and the parameter reads from it."""
    v = stub.swarm.vehicle(2)
    assert stub.call(lambda: v.ap.get_param("FS_GCS_ENABL")) == 0.0
    before = stub.call(lambda: dict(v.stats.received_by_type))
    r = run_daemon(["--mission", str(MISSION), "--mavlink", url(stub, 2), "--key-file", str(key_file),
                    "--connect-timeout", "20"])
    assert_refused(r, 2, "FS_GCS_ENABL = 0", "set FS_GCS_ENABL = 1", "--allow-no-failsafe")
    wait_until(lambda: stub.call(lambda: len(v.clients)) == 0, 5, "the daemon's connection closed")
    after = stub.call(lambda: dict(v.stats.received_by_type))
    got = {t: n - before.get(t, 0) for t, n in after.items() if n != before.get(t, 0)}
    assert set(got) <= {"HEARTBEAT", "PARAM_REQUEST_READ"}, got  # no PARAM_SET, COMMAND_*, SET_MODE
    assert got.get("PARAM_REQUEST_READ", 0) >= 7  # each of the preflight parameters asked
    assert stub.call(lambda: (v.ap.armed, int(v.ap.mode), v.ap.get_param("TKOFF_ALT"))) == (
        False, PlaneMode.MANUAL, 50.0)
