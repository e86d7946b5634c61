"""vl-gcs against fake agents over real Zenoh sessions on loopback (no multicast, explicit ports).

The fake agents are real :class:`onboard.adapters.peers.PeerLink` instances ticking at 10 Hz from a
background thread, on a clock that runs 10x faster than the wall clock and 1000 s ahead of
it (a SITL under ``--speedup 10``), so every timestamp the GCS writes or judges goes through
its SwarmClock. The CLI runs in-process: ``gcs.cli.run([...])`` raising SystemExit.
"""

from __future__ import annotations

import _thread
import io
import json
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.cli import render, run
from gcs.view import SwarmView
from onboard.adapters.peers import PeerLink, PeerLinkConfig
from protocol import AgentState, CommandCode, Health
from protocol.ardupilot import PlaneMode
from protocol.flags import Flag
from protocol.keys import write_key_file
from protocol.keyspace import state_key
from protocol.shared.zenoh_session import ZenohSettings, open_session
from sitl.ports import free_ports

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

KEY = bytes(range(50, 82))
SWARM = "gcstest"
SPEEDUP = 10.0
READY = Flag.ON_CIRCLE | Flag.PATTERN | Flag.READY
GUIDED, LOITER = PlaneMode.GUIDED, PlaneMode.LOITER


class AgentClock:
    """The swarm's time: SPEEDUP times the wall clock, far from the GCS's UNIX time."""

    def __init__(self) -> None:
        self._t0 = time.time() + 1000.0
        self._m0 = time.monotonic()

    def __call__(self) -> float:
        return self._t0 + SPEEDUP * (time.monotonic() - self._m0)


class MuteLink(PeerLink):
    """A daemon that receives commands but never acks them (stalled phase manager, dead radio)."""

    def service(self) -> None:
        pass


class FakeAgent:
    def __init__(self, sysid: int, clock: Any, *, mute: bool = False) -> None:
        self.sysid = sysid
        self.port = free_ports(1)[0]
        self.phase = 1
        self.flags: int = READY
        self.mode = GUIDED
        self.health = Health.ARMED | Health.TELEMETRY | Health.POSITION | Health.COMMANDING
        self.published_epoch: int | None = None  # None: relay the link's own epoch
        cfg = PeerLinkConfig(
            swarm=SWARM, sysid=sysid, auto_ack=not mute,
            zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{self.port}",)),
        )  # fmt: skip
        self.link = (MuteLink if mute else PeerLink)(cfg, KEY, clock=clock)
        self.link.open()
        self.ticks = 0

    def tick(self) -> None:
        self.link.publish_state(
            lat=43.56 + self.sysid * 1e-4, lon=1.48, alt=200.0 + 10 * self.sysid, vn=15.0, ve=0.0, vd=0.0,
            phase=self.phase, flags=self.flags, epoch=self.published_epoch,
            command=None if self.published_epoch is None else CommandCode.ABORT,
        )  # fmt: skip
        if self.ticks % 5 == 0:  # statuses at 2 Hz: the GCS waits for one of each agent
            self.link.publish_status(mode=self.mode, health=self.health, airspeed=15.2, slot_distance=3.5,
                                     peers=2, telemetry_age=0.1, nacks=0)  # fmt: skip
        self.ticks += 1


class Swarm:
    def __init__(self) -> None:
        self.clock = AgentClock()
        self.agents: dict[int, FakeAgent] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def add(self, sysid: int, *, clock_offset: float = 0.0, **kw: Any) -> FakeAgent:
        """``clock_offset`` (s): the agent's autopilot clock is that far off the others'."""
        clock = self.clock if clock_offset == 0.0 else (lambda: self.clock() + clock_offset)
        a = FakeAgent(sysid, clock, **kw)
        with self._lock:
            self.agents[sysid] = a
        return a

    def remove(self, sysid: int) -> None:
        with self._lock:
            a = self.agents.pop(sysid)
        a.link.close()

    def endpoints(self) -> list[str]:
        with self._lock:
            return [f"tcp/127.0.0.1:{a.port}" for a in self.agents.values()]

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            with self._lock:
                agents = list(self.agents.values())
            for a in agents:
                a.tick()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for k in list(self.agents):
            self.remove(k)


@pytest.fixture(scope="module")
def swarm() -> Iterator[Swarm]:
    s = Swarm()
    try:
        for k in (1, 2, 3):
            s.add(k)
        yield s
    finally:
        s.close()


@pytest.fixture
def team(swarm: Swarm) -> Iterator[Swarm]:
    """The module's swarm, reset to 'all ready' after each test."""
    yield swarm
    for k in [k for k in swarm.agents if k not in (1, 2, 3)]:
        swarm.remove(k)
    for a in swarm.agents.values():
        a.phase, a.flags, a.mode, a.published_epoch = 1, READY, GUIDED, None
        a.link.take_commands()


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    p = tmp_path / "swarm.key"
    write_key_file(p, KEY)
    return p


def zenoh_file(tmp_path: Path, swarm: Swarm) -> Path:
    """What an operator is given: a JSON5 Zenoh config reaching the agents."""
    p = tmp_path / "zenoh.json5"
    conf = {
        "mode": "peer",
        "connect": {"endpoints": swarm.endpoints()},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    p.write_text("// the swarm of this test\n" + json.dumps(conf, indent=2))
    return p


def gcs(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        run(list(argv))
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def base_args(tmp_path: Path, swarm: Swarm, key_file: Path) -> list[str]:
    return ["--zenoh-config", str(zenoh_file(tmp_path, swarm)), "--key-file", str(key_file), "--swarm", SWARM]


def row(out: str, sysid: int) -> str:
    """The table row of ``sysid`` (rich draws "│     2 │ ...")."""
    m = re.search(rf"^│\s+{sysid} │.*$", out, re.M)
    assert m, f"no row for sysid {sysid} in:\n{out}"
    return m.group(0)


# ---------------------------------------------------------------------- status
def test_status_prints_every_agent_and_its_mode(team: Swarm, tmp_path: Path, key_file: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    team.agents[2].mode = LOITER
    team.agents[3].mode = 99  # not an ArduPlane mode we know: shown as the number
    team.agents[3].phase, team.agents[3].flags = 0, 0
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "status")
    assert code == 0, err
    r1, r2, r3 = row(out, 1), row(out, 2), row(out, 3)
    assert "GUIDED" in r1 and "ready" in r1 and "210.0" in r1 and "15.2" in r1 and "3.5" in r1
    assert "LOITER" in r2 and "not in GUIDED (mode LOITER)" in r2
    assert " 99 " in r3 and "phase 0: taking off" in r3
    assert "GCS rejected: -" in out


def test_status_shows_an_agent_whose_clock_is_off(team: Swarm, tmp_path: Path, key_file: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """Agent 4's autopilot clock is 3 s ahead of the others' (10x: 0.3 s of wall time): it is
    shown, live, with its offset flagged, and nothing of it is refused."""
    team.add(4, clock_offset=3.0)
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "status")
    assert code == 0, err
    r4 = row(out, 4)
    assert "lost" not in r4 and "ready" in r4
    m = re.search(r"([+-]\d+\.\d\d)", r4)
    assert m and abs(float(m.group(1)) - 3.0) < 0.3, r4  # relative to the reference, one of 1..3
    for k in (1, 2, 3):
        m = re.search(r"([+-]\d+\.\d\d)", row(out, k))
        assert m and abs(float(m.group(1))) < 0.3, row(out, k)
    assert "GCS rejected: -" in out


def test_status_with_nobody_there(tmp_path: Path, key_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.json5"
    nobody = {"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{free_ports(1)[0]}"]},
              "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}  # fmt: skip
    empty.write_text(json.dumps(nobody))
    code, _, err = gcs(capsys, "--zenoh-config", str(empty), "--key-file", str(key_file), "--swarm", SWARM,
                         "status", "--wait", "0.8")  # fmt: skip
    assert code == 1
    assert f"no agent of swarm {SWARM} heard in 0.8 s" in err


def test_forgeries_are_counted_not_shown(team: Swarm, tmp_path: Path, key_file: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    stop = threading.Event()
    other_key = b"x" * 32

    def forge() -> None:
        with open_session(ZenohSettings(connect=tuple(team.endpoints()), listen=())) as s:
            seq = 0
            while not stop.wait(0.05):  # traffic for as long as the GCS listens
                seq += 1
                now = team.clock()
                s.put(state_key(SWARM, 7), b"\x01\x01 not a state at all")
                s.put(state_key(SWARM, 7), AgentState.from_si(
                    sysid=7, seq=seq, time_s=now + 30.0, lat=43.5, lon=1.4, alt=100.0, vn=0, ve=0, vd=0,
                    phase=1, flags=READY).encode(other_key))  # fmt: skip

    t = threading.Thread(target=forge, daemon=True)
    t.start()
    try:
        code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "status")
    finally:
        stop.set()
        t.join()
    assert code == 0, err
    line = next(ln for ln in out.splitlines() if ln.startswith("GCS rejected:"))
    assert re.search(r"decode [1-9]", line) and re.search(r"auth [1-9]", line), line
    assert not re.search(r"^│\s+7 │", out, re.M), out
    for k in (1, 2, 3):
        row(out, k)


# ---------------------------------------------------------------------- go
def test_go_refused_when_one_member_is_not_ready(team: Swarm, tmp_path: Path, key_file: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    team.agents[2].flags = Flag.ON_CIRCLE | Flag.PATTERN  # not yet READY: settling
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "go")
    assert code == 3, (out, err)
    assert "sysid 2: settling (criteria must hold for the dwell time)" in err
    assert "sysid 1" not in err and "sysid 3" not in err
    assert all(a.link.take_commands() == [] for a in team.agents.values())  # nothing was sent


@pytest.mark.parametrize(("flags", "phase", "mode", "reason"), [
    (Flag.PATTERN, 1, GUIDED, "not on the circle"),
    (Flag.ON_CIRCLE, 1, GUIDED, "not in the splay pattern yet"),
    (READY | Flag.HOLD, 1, GUIDED, "not in GUIDED"),
    (READY, 3, GUIDED, "phase 3: already past the waiting phase"),
])  # fmt: skip
def test_go_names_the_reason(team: Swarm, tmp_path: Path, key_file: Path, capsys: pytest.CaptureFixture[str],
                             flags: int, phase: int, mode: int, reason: str) -> None:  # fmt: skip
    a = team.agents[3]
    a.flags, a.phase, a.mode = flags, phase, mode
    code, _, err = gcs(capsys, *base_args(tmp_path, team, key_file), "go", "--wait", "2")
    assert code == 3
    assert f"sysid 3: {reason}" in err, err


def test_go_accepted_when_all_ready(team: Swarm, tmp_path: Path, key_file: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    for a in team.agents.values():
        a.published_epoch = 4  # the team is in epoch 4 (an earlier abort): GO must take a later one
    before = {k: a.link.epoch_info().epoch for k, a in team.agents.items()}
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "go")
    assert code == 0, (out, err)
    for k, a in team.agents.items():
        assert f"sysid {k}: ACCEPTED" in out
        cmds = a.link.take_commands()
        assert [c.code for c in cmds] == [CommandCode.GO], k
        # Accepted at all proves the command was stamped in the swarm's time: the agents' clock runs
        # 10x and 1000 s ahead of the wall clock, so a wall-clock stamp would be refused as stale.
        # (Their stale/future counters are not asserted: they also count the other fake agents'
        # states, which a loaded machine may deliver more than 100 ms of wall time late.)
        assert cmds[0].epoch > max(4, before[k]) and cmds[0].sender == 255


def test_go_reaches_an_agent_whose_clock_is_off(team: Swarm, tmp_path: Path, key_file: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """The command is stamped on one agent's clock; agent 4's is 3 s ahead of it: 4 obeys (it
    judges a command against its peers' clocks too) and its ack is not refused as future."""
    late = team.add(4, clock_offset=3.0)
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "go")
    assert code == 0, (out, err)
    assert all(f"sysid {k}: ACCEPTED" in out for k in (1, 2, 3, 4)), out
    assert [c.code for c in late.link.take_commands()] == [CommandCode.GO]


def test_go_with_an_agent_that_never_acks(team: Swarm, tmp_path: Path, key_file: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    mute = team.add(4, mute=True)
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "go", "--timeout", "1.5")
    assert code == 4, (out, err)
    assert "no ack from sysid 4" in err
    assert [c.code for c in mute.link.take_commands()] == [CommandCode.GO]  # it got it, it just never answered
    for k in (1, 2, 3):
        assert f"sysid {k}: ACCEPTED" in out


# ---------------------------------------------------------------------- abort
def test_abort_rtl_reaches_everyone(team: Swarm, tmp_path: Path, key_file: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    team.agents[1].phase = 3  # abort needs no readiness
    code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "abort", "--rtl")
    assert code == 0, (out, err)
    for k, a in team.agents.items():
        assert [c.code for c in a.link.take_commands()] == [CommandCode.ABORT_RTL], k
        assert f"sysid {k}: ACCEPTED" in out


# ---------------------------------------------------------------------- watch
def test_watch_ends_cleanly_on_ctrl_c(team: Swarm, tmp_path: Path, key_file: Path, capsys: pytest.CaptureFixture[str],
                                      monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    from gcs import cli as gcs_cli

    shown = threading.Condition()
    frames: list[int] = []  # agents in each frame the console drew

    def spy(view: SwarmView) -> Any:
        with shown:
            frames.append(len(view.agents()))
            shown.notify_all()
        return render(view)

    monkeypatch.setattr(gcs_cli, "render", spy)
    # interrupt_main() does nothing while SIGINT is ignored, as it is in a test run started in
    # the background of a shell without job control: Ctrl-C's handler, as in a terminal.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)

    def operator() -> None:  # presses Ctrl-C once the console has shown the whole team
        with shown:
            shown.wait_for(lambda: frames and frames[-1] == 3, 10)
        _thread.interrupt_main()

    t = threading.Thread(target=operator, daemon=True)
    t.start()
    try:
        code, out, err = gcs(capsys, *base_args(tmp_path, team, key_file), "watch")
    finally:
        signal.signal(signal.SIGINT, previous)
    t.join()
    assert code == 0
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    for k in (1, 2, 3):  # the last frame stays on screen
        row(out, k)


def test_a_silent_member_shows_as_lost(team: Swarm) -> None:
    from rich.console import Console

    late = team.add(5)
    with open_session(ZenohSettings(connect=tuple(team.endpoints()), listen=())) as s, \
            SwarmView(s, SWARM, KEY) as view:  # fmt: skip
        assert view.wait_for(lambda v: 5 in v.members() and v.agent(5).status is not None, 10)
        assert late is team.agents[5]
        team.remove(5)
        assert view.wait_for(lambda v: 5 not in v.members(), 10)
        buf = io.StringIO()
        Console(file=buf, width=200).print(render(view))
    out = buf.getvalue()
    assert "lost (" in row(out, 5) and "ready" in row(out, 1)


# ---------------------------------------------------------------------- set-up errors
def _one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], err


def test_bad_key_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    loose = tmp_path / "loose.key"
    loose.write_text(KEY.hex())
    os.chmod(loose, 0o644)
    code, _, err = gcs(capsys, "--key-file", str(loose), "--swarm", SWARM, "status")
    _one_line_error(code, err, "loose.key", "too open")
    code, _, err = gcs(capsys, "--key-file", str(tmp_path / "missing.key"), "status")
    _one_line_error(code, err, "missing.key")


def test_bad_zenoh_config_swarm_and_flags(tmp_path: Path, key_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = gcs(capsys, "--key-file", str(key_file), "--zenoh-config", str(tmp_path / "nope.json5"), "status")
    _one_line_error(code, err, "nope.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', connect: { endpoints: [ 'not an endpoint' ] } ")
    code, _, err = gcs(capsys, "--key-file", str(key_file), "--zenoh-config", str(bad), "status")
    _one_line_error(code, err, "zenoh")
    code, _, err = gcs(capsys, "--key-file", str(key_file), "--swarm", "no/slashes", "status")
    _one_line_error(code, err, "swarm name")
    code, _, err = gcs(capsys, "--insecure", "go", "--timeout", "soon")
    _one_line_error(code, err, "--timeout")
    code, _, err = gcs(capsys, "--insecure", "frobnicate")
    _one_line_error(code, err, "frobnicate")


def test_env_key_and_insecure_are_accepted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from gcs.cli import build_parser, make_config
    from protocol.keys import insecure_key

    monkeypatch.setenv("VLSWARM_KEY", KEY.hex())
    conf = make_config(build_parser().parse_args(["status"]))
    assert conf.key == KEY and conf.swarm == "paper" and conf.operator_id == 255
    assert conf.zenoh.listen == () and "tcp/127.0.0.1:17401" in conf.zenoh.connect
    monkeypatch.delenv("VLSWARM_KEY")
    assert make_config(build_parser().parse_args(["--insecure", "status"])).key == insecure_key()


def test_report_delegates_to_gcs_report(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse
    import types

    seen: list[argparse.Namespace] = []
    fake = types.ModuleType("gcs.report")
    fake.add_arguments = lambda p: (p.add_argument("dir"), p.add_argument("--dpi", type=int))  # type: ignore[attr-defined]
    fake.main = lambda args: seen.append(args) or 0  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "gcs.report", fake)
    code, _, err = gcs(capsys, "report", "--dpi", "90", "out/run1")
    assert code == 0, err
    assert (seen[0].dir, seen[0].dpi) == ("out/run1", 90)
    code, _, err = gcs(capsys, "report", "out", "--dpi", "many")
    _one_line_error(code, err, "--dpi")
