"""The daemon's failsafes with real processes: one stub vehicle at 10x, one `vl-onboard` flying it.

A daemon alone in its team flies phase 1 by itself (circling the beacon as a team of one), so
each test starts from the same place: the aircraft in GUIDED, the daemon in phase 1. Then:
SIGTERM (the daemon parks it in LOITER), SIGKILL (the autopilot's own GCS failsafe, fed until
then by the daemon's heartbeats, brings it home), the telemetry link cut (the daemon stops
talking, then resumes), the GPS fix lost (the daemon hands over to LOITER). The stub has the
GCS failsafe set as the README asks (FAILSAFE); the tests of its absence fly with
``--allow-no-failsafe``, the only way the daemon flies without it.

Everything is read from the stub (its autopilot's mode and failsafe state, what its MAVLink
side received) and from the daemon's events log; waits poll conditions, never sleep blind.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from support import FAILSAFE, PAPER, ROOT, vl_onboard, wait_until

from onboard.mission import load
from protocol.ardupilot import MavCmd, PlaneMode
from protocol.keys import write_key_file
from protocol.shared.zenoh_session import loopback_config_text
from sitl.faults import FaultPlan
from sitl.mavlink_server import Swarm, SwarmThread, start_in_thread
from sitl.ports import free_ports
from sitl.relay import TcpRelay

pytestmark = pytest.mark.integration

MISSION = PAPER
SPEEDUP = 10.0
# The twins started together fly slower: the start-ups of two processes differ by tenths of a
# wall second, which at 10x is seconds of autopilot time, near the tie's TWIN_TIE_SEQ.
TWIN_SPEEDUP = 3.0
GUIDED_CHANGE = (MavCmd.GUIDED_CHANGE_SPEED, MavCmd.GUIDED_CHANGE_ALTITUDE, MavCmd.GUIDED_CHANGE_HEADING)
# ArduPlane's GCS failsafe as the README has operators set it: heartbeats from MAV_GCS_SYSID
# (the daemon's --gcs-sysid, 255) feed it; FS_LONG_TIMEOUT s without one -> FS_LONG_ACTN 1, RTL.
FAILSAFE_PARAMS = {**FAILSAFE, "MAV_GCS_SYSID": 255}
# ArduPlane's factory defaults: the GCS failsafe off.
NO_FAILSAFE = {"FS_GCS_ENABL": 0, "FS_LONG_ACTN": 0, "FS_LONG_TIMEOUT": 5.0}


class Flight:
    """One stub vehicle (sysid 1) and one daemon flying it."""

    def __init__(self, tmp: Path, params: dict[str, float] = FAILSAFE_PARAMS, *extra: str,
                 mission: Path = MISSION) -> None:
        self.tmp = tmp
        self.faults = FaultPlan()
        base = free_ports(1)[0]
        self.h: SwarmThread = start_in_thread(Swarm(1, base_port=base, speedup=SPEEDUP, faults=self.faults,
                                                    params=params))
        self.v = self.h.swarm.vehicle(1)
        key = tmp / "swarm.key"
        write_key_file(key)
        conf = tmp / "zenoh.json5"
        self.endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
        conf.write_text(loopback_config_text([self.endpoint], []))
        self.key = key
        self.logs = tmp / "logs"
        self.out = tmp / "daemon.out"
        self.proc = subprocess.Popen(
            vl_onboard(mission, base, 1, key, conf, self.logs, *extra),
            stdout=self.out.open("w"), stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )

    # ---------------------------------------------------------------- reading the stub and the logs
    def call(self, fn: Callable[[], object]) -> object:
        return self.h.call(fn)

    @property
    def now(self) -> float:
        return self.h.swarm.now

    def mode(self) -> int:
        return int(self.v.ap.mode)

    def guided_commands(self) -> int:
        return self.call(lambda: sum(self.v.stats.commands.get(c, 0) for c in GUIDED_CHANGE))

    def events(self) -> list[str]:
        f = self.logs / "events-1.jsonl"
        if not f.exists():
            return []
        return [json.loads(ln)["text"] for ln in f.read_text().splitlines() if ln.endswith("}")]

    def alive(self) -> None:
        if self.proc.poll() is not None:
            pytest.fail(f"vl-onboard exited with {self.proc.returncode}:\n{self.out.read_text()[-3000:]}")

    def wait(self, cond: Callable[[], bool], sim_s: float, what: str, daemon: bool = True) -> None:
        """Wait at most ``sim_s`` simulated seconds (plus a wall margin for a loaded machine)."""
        wait_until(cond, sim_s / SPEEDUP + 5.0, what, check=self.alive if daemon else lambda: None)

    def in_phase_1(self) -> None:
        # Take-off (settle, arm, climb) and the leg to WP0 take about 45 simulated seconds.
        try:
            self.wait(lambda: self.mode() == PlaneMode.GUIDED and "phase 0 -> 1: at WP0" in self.events(), 120,
                      "GUIDED in phase 1")
        except pytest.fail.Exception:
            modes = self.call(lambda: [(round(t, 1), PlaneMode(m).name) for t, m in self.v.ap.modes])
            pytest.fail(f"not GUIDED in phase 1 at t = {self.now:.0f} s: modes {modes}, events {self.events()}")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.h.stop()


@pytest.fixture
def flight(tmp_path: Path) -> Iterator[Flight]:
    f = Flight(tmp_path)
    try:
        yield f
    finally:
        f.close()


@pytest.fixture
def flight_without_gcs_failsafe(tmp_path: Path) -> Iterator[Flight]:
    """ArduPlane's defaults, flown only because the operator said --allow-no-failsafe."""
    f = Flight(tmp_path, NO_FAILSAFE, "--allow-no-failsafe")
    try:
        yield f
    finally:
        f.close()


def test_sigterm_leaves_the_aircraft_in_loiter(flight: Flight) -> None:
    flight.in_phase_1()
    t_term = flight.now
    flight.proc.send_signal(signal.SIGTERM)
    assert flight.proc.wait(timeout=5) == 0, flight.out.read_text()[-2000:]
    ap = flight.v.ap
    modes, last_hb = flight.call(lambda: ([(t, m) for t, m in ap.modes if t >= t_term], ap._gcs_last_seen))
    assert modes and modes[0][1] == PlaneMode.LOITER, modes  # the daemon's LOITER, confirmed before it exits
    assert "daemon stopping: LOITER" in flight.events()
    # Its heartbeats stopped with it: FS_LONG_TIMEOUT later the GCS failsafe takes LOITER to RTL,
    # as ArduPlane does. Nothing else changes the mode.
    timeout = FAILSAFE_PARAMS["FS_LONG_TIMEOUT"]
    flight.wait(lambda: flight.mode() == PlaneMode.RTL, timeout + 2.0, "RTL from the GCS failsafe", daemon=False)
    modes = flight.call(lambda: [(t, m) for t, m in ap.modes if t >= t_term])
    assert [m for _, m in modes] == [PlaneMode.LOITER, PlaneMode.RTL], modes
    assert ap.failsafe and timeout <= modes[1][0] - last_hb <= timeout + 1.0
    # The summary is written at the stop, after the last tick (how many ticks that is depends on
    # the machine's load: 2-10 a simulated second at 10x).
    summary = json.loads((flight.logs / "daemon-1.json").read_text())
    rows = (flight.logs / "ticks-1.csv").read_text().splitlines()[1:]
    assert summary["ticks"] == len(rows) > 0 and summary["phases"][-1][0] == 1


def test_sigterm_with_on_stop_rtl_leaves_the_aircraft_in_rtl(tmp_path: Path) -> None:
    """safety.on_stop = "rtl": the daemon's stop asks for RTL, confirmed before it exits, and
    nothing changes the mode after (the GCS failsafe, when it fires, finds RTL already)."""
    text = MISSION.read_text().replace('on_stop = "loiter"', 'on_stop = "rtl"')
    assert 'on_stop = "rtl"' in text
    mission = tmp_path / "rtl.toml"
    mission.write_text(text)
    f = Flight(tmp_path, mission=mission)
    try:
        f.in_phase_1()
        t_term = f.now
        f.proc.send_signal(signal.SIGTERM)
        assert f.proc.wait(timeout=5) == 0, f.out.read_text()[-2000:]
        ap = f.v.ap
        modes = f.call(lambda: [(t, m) for t, m in ap.modes if t >= t_term])
        assert [m for _, m in modes] == [PlaneMode.RTL], modes  # the daemon's RTL, confirmed before it exits
        assert modes[0][0] - t_term <= 3.0 * SPEEDUP  # within the 3 s (wall) of its confirmation
        assert "daemon stopping: RTL" in f.events() and "daemon stopping: LOITER" not in f.events()
        t_exit = f.now
        f.wait(lambda: f.now >= t_exit + FAILSAFE_PARAMS["FS_LONG_TIMEOUT"] + 2.0,
               FAILSAFE_PARAMS["FS_LONG_TIMEOUT"] + 3.0, "the GCS failsafe's time and more", daemon=False)
        assert f.call(lambda: [m for t, m in ap.modes if t >= t_term]) == [PlaneMode.RTL]
    finally:
        f.close()


def home_distance(f: Flight) -> float:
    """Horizontal distance of the aircraft (its truth) from the stub's home, m."""
    o = load(MISSION).origin
    (lat, lon, alt), home = f.call(lambda: (f.v.ap.truth(), f.v.ap.home))
    e, n, _ = o.to_enu(lat, lon, alt)
    he, hn, _ = o.to_enu(*home)
    return float(((e - he) ** 2 + (n - hn) ** 2) ** 0.5)


def test_sigkill_brings_the_aircraft_home_through_the_gcs_failsafe(flight: Flight) -> None:
    f = flight
    ap = f.v.ap
    timeout = FAILSAFE_PARAMS["FS_LONG_TIMEOUT"]
    f.in_phase_1()
    # Control: with the daemon alive, three failsafe timeouts pass without the failsafe.
    t0 = f.now
    hb0 = f.call(lambda: f.v.stats.received_by_type.get("HEARTBEAT", 0))
    f.wait(lambda: ap.failsafe or f.mode() != PlaneMode.GUIDED or f.now >= t0 + 3 * timeout, 3 * timeout,
           "three failsafe timeouts")
    assert not ap.failsafe and f.mode() == PlaneMode.GUIDED
    heartbeats = f.call(lambda: f.v.stats.received_by_type.get("HEARTBEAT", 0)) - hb0
    assert heartbeats >= 3 * timeout * 0.8  # about 1 Hz of the autopilot's clock, from sysid 255

    f.proc.kill()  # no clean-up, no LOITER: only the autopilot can save the aircraft now
    f.proc.wait(5)
    t_kill = f.now
    d_kill = home_distance(f)
    far = [d_kill]

    def rtl() -> bool:
        far.append(home_distance(f))
        return f.mode() == PlaneMode.RTL

    f.wait(rtl, timeout + 2.0, "RTL from the GCS failsafe", daemon=False)
    t_rtl, last_hb = f.call(lambda: (f.h.swarm.now, ap._gcs_last_seen))
    assert ap.failsafe
    assert last_hb >= t_kill - 1.5  # the daemon heartbeated until it died...
    assert timeout <= t_rtl - last_hb <= timeout + 1.0  # ...and its silence, FS_LONG_TIMEOUT of it, is the trigger
    assert t_rtl - t_kill <= timeout + 1.0
    # Not a fly-away: RTL circles home. A fly-away at 15 m/s would be 1.6 km out 110 s after the kill.
    f.wait(lambda: far.append(home_distance(f)) is None and f.now >= t_rtl + 90.0, 90.0, "90 s of RTL",
           daemon=False)
    d = home_distance(f)
    print(f"RTL {t_rtl - t_kill:.1f} s after the kill; from home: {d_kill:.0f} m at the kill, at most "
          f"{max(far):.0f} m, {d:.0f} m 90 s after RTL")
    assert f.mode() == PlaneMode.RTL
    assert max(far) <= d_kill + 150.0 and d <= 150.0, (d_kill, max(far), d)


def test_telemetry_lost_then_back(flight_without_gcs_failsafe: Flight) -> None:
    f = flight_without_gcs_failsafe
    f.in_phase_1()
    stats = f.v.stats
    f.call(lambda: f.faults.cut_link(1, at=f.h.swarm.now))
    # telemetry_timeout is 2 s of wall clock (the autopilot's clock is what stopped).
    wait_until(lambda: "telemetry lost: not commanding" in f.events(), 2.0 + 3.0, "telemetry lost", check=f.alive)
    heard_before = f.call(lambda: sum(stats.dropped_in_by_type.values()))
    cmds_before = f.guided_commands()
    t = f.now
    f.wait(lambda: f.now >= t + 2.0 * SPEEDUP, 2.5 * SPEEDUP, "2 s of wall clock with the link cut")
    # Silence while deaf: no command and no heartbeat reached the (cut) link.
    lost_in = f.call(lambda: dict(stats.dropped_in_by_type))
    assert sum(lost_in.values()) == heard_before, f"sent while lost: {lost_in}"
    assert f.mode() == PlaneMode.GUIDED  # the GCS failsafe is off here: the aircraft flew on

    f.call(lambda: f.faults.restore_link(1))
    wait_until(lambda: "telemetry back" in f.events(), 5.0, "telemetry back", check=f.alive)
    f.wait(lambda: f.guided_commands() > cmds_before + 3, 10.0, "GUIDED commands again")
    assert f.mode() == PlaneMode.GUIDED
    refused = f.call(lambda: [k for k in stats.rejected if k.startswith("command 4300")])
    assert not refused  # the setpoints after the loss are accepted: nothing stale or out of mode


def test_gps_fix_lost_hands_over_to_loiter(flight: Flight) -> None:
    f = flight
    f.in_phase_1()
    t_loss = f.now
    f.call(lambda: f.faults.gps_loss(1, at=f.h.swarm.now, until=f.h.swarm.now + 10.0))
    f.wait(lambda: f.mode() != PlaneMode.GUIDED, 2.0, "LOITER after the GPS loss")
    assert f.mode() == PlaneMode.LOITER
    assert f.now - t_loss <= 2.0 + 0.5  # the poll itself may lag a few simulated tenths
    f.wait(lambda: "position invalid: LOITER" in f.events(), 2.0, "the event logged")
    cmds = f.guided_commands()
    # The fix comes back after 10 s: the daemon respects LOITER rather than fighting for GUIDED.
    f.wait(lambda: f.now >= t_loss + 15.0, 15.0, "the fix back and 5 s more")
    assert f.mode() == PlaneMode.LOITER
    assert f.guided_commands() == cmds


def test_gcs_abort_rtl_reaches_the_autopilot(flight: Flight) -> None:
    """`vl-gcs abort --rtl`, a process, through the real peer layer: the daemon acks and flies RTL."""
    f = flight
    f.in_phase_1()
    gcs_conf = f.tmp / "gcs.json5"
    gcs_conf.write_text(loopback_config_text([], [f.endpoint]))
    r = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "--zenoh-config", str(gcs_conf), "--key-file", str(f.key),
         "--swarm", "paper", "abort", "--rtl", "--timeout", "10"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    f.wait(lambda: f.mode() == PlaneMode.RTL, 3.0, "RTL after abort --rtl")
    assert "operator abort_rtl epoch 1" in f.events()
    # The daemon no longer flies it: RTL is the autopilot's, and no GUIDED setpoint follows.
    cmds = f.guided_commands()
    t = f.now
    f.wait(lambda: f.now >= t + 5.0, 5.0, "5 s in RTL")
    assert f.mode() == PlaneMode.RTL and f.guided_commands() == cmds


def test_sigkill_without_the_gcs_failsafe_leaves_the_aircraft_circling_wp0(
        flight_without_gcs_failsafe: Flight) -> None:
    """The GCS failsafe off (ArduPlane's default): the forced roll lapses 3 s after the daemon
    dies, and GUIDED goes back to loitering its guided point, WP0 at the aircraft's layer.
    With the heading hold the daemon used before, the aircraft flew straight on (2.1 -> 4.5 km)."""
    f = flight_without_gcs_failsafe
    f.in_phase_1()
    f.proc.kill()
    f.proc.wait(5)
    t_kill = f.now
    f.wait(lambda: f.now >= t_kill + 90.0, 95.0, "90 s after the kill", daemon=False)
    assert f.mode() == PlaneMode.GUIDED and not f.v.ap.failsafe
    mission = load(MISSION)
    lat, lon, alt = f.call(f.v.ap.truth)
    e, n, _ = mission.origin.to_enu(lat, lon, alt)
    w = mission.waiting
    d = ((e - w.wp0.east) ** 2 + (n - w.wp0.north) ** 2) ** 0.5
    assert d <= w.R0 + 25.0, f"{d:.0f} m from WP0 90 s after the daemon died"


def test_the_override_flies_without_the_gcs_failsafe_and_says_so_loudly(
        flight_without_gcs_failsafe: Flight) -> None:
    """--allow-no-failsafe: the refusal (test_onboard_cli) becomes a warning event, and it flies."""
    f = flight_without_gcs_failsafe
    f.wait(lambda: f.mode() == PlaneMode.GUIDED and f.guided_commands() > 0, 120, "GUIDED setpoints")
    unsafe = [e for e in f.events() if e.startswith("UNSAFE: ")]
    assert len(unsafe) == 2, f.events()  # FS_GCS_ENABL 0 and FS_LONG_ACTN 0, each named
    assert unsafe[0].startswith("UNSAFE: FS_GCS_ENABL = 0") and "--allow-no-failsafe" in unsafe[0]
    assert unsafe[1].startswith("UNSAFE: FS_LONG_ACTN = 0")


class InProcess:
    """One stub vehicle and a Daemon run in this process, so that a fault can be injected into
    it; its run() goes on in a thread, and ``outcome`` gets what it returned or raised."""

    def __init__(self, tmp: Path) -> None:
        import threading

        from onboard.adapters.daemon import Daemon, DaemonConfig
        from onboard.adapters.mavlink_link import LinkConfig
        from protocol.shared.zenoh_session import ZenohSettings

        base = free_ports(1)[0]
        self.h = start_in_thread(Swarm(1, base_port=base, speedup=SPEEDUP, params=FAILSAFE))
        self.v = self.h.swarm.vehicle(1)
        conf = tmp / "zenoh.json5"
        conf.write_text(loopback_config_text([f"tcp/127.0.0.1:{free_ports(1)[0]}"], []))
        cfg = DaemonConfig(mission=load(MISSION), link=LinkConfig(f"tcp:127.0.0.1:{base}"),
                           key=b"k" * 8 + bytes(range(24)), sysid=1, zenoh=ZenohSettings(config_file=str(conf)),
                           log_dir=tmp / "logs")
        self.stop = threading.Event()
        self.d = Daemon(cfg, self.stop)
        self.outcome: list[object] = []
        self.thread = threading.Thread(target=self._fly, daemon=True)
        self.thread.start()

    def _fly(self) -> None:
        try:
            self.outcome.append(self.d.run())
        except BaseException as e:  # what the tests are about
            self.outcome.append(e)

    def in_phase_1(self) -> None:
        d, v = self.d, self.v
        wait_until(lambda: d.core is not None and d.core.manager.phase >= 1 and int(v.ap.mode) == PlaneMode.GUIDED,
                   140 / SPEEDUP + 10, "GUIDED in phase 1",
                   check=lambda: None if self.thread.is_alive() else pytest.fail(f"daemon stopped: {self.outcome}"))

    def close(self) -> None:
        self.h.stop()


@pytest.fixture
def in_process(tmp_path: Path) -> Iterator[InProcess]:
    f = InProcess(tmp_path)
    try:
        yield f
    finally:
        f.close()


def test_an_internal_error_hands_the_aircraft_to_loiter(in_process: InProcess) -> None:
    """Any exception in the loop: LOITER is commanded and confirmed, then the error propagates
    (vl-onboard prints one line and exits 3). In-process, so that the fault can be injected."""
    f = in_process
    f.in_phase_1()

    def broken(*a: object, **k: object) -> None:
        raise ZeroDivisionError("injected")

    assert f.d.core is not None
    f.d.core.step = broken  # type: ignore[method-assign]
    f.thread.join(15.0)
    assert not f.thread.is_alive() and f.outcome and isinstance(f.outcome[0], ZeroDivisionError)
    assert int(f.v.ap.mode) == PlaneMode.LOITER


def test_a_hung_zenoh_session_does_not_hold_the_exit(in_process: InProcess) -> None:
    """Stopped in flight with a Zenoh session that never closes: LOITER is confirmed and run()
    returns within the LOITER window plus daemon.CLOSE_S, marking the daemon hung (vl-onboard
    then exits without joining Zenoh's threads). Before, the process hung for minutes."""
    import threading
    import time

    from onboard.adapters import daemon as dmod

    f = in_process
    f.in_phase_1()
    peers = f.d.peers
    assert peers is not None
    forever = threading.Event()
    real_close = peers.close
    peers.close = forever.wait  # type: ignore[method-assign]
    try:
        t0 = time.monotonic()
        f.stop.set()
        f.thread.join(3.0 + dmod.CLOSE_S + 2.0)
        took = time.monotonic() - t0
        assert not f.thread.is_alive(), "run() did not return with Zenoh hung"
        assert f.outcome == [0] and f.d.hung and took <= 3.0 + dmod.CLOSE_S + 1.0, took
        assert int(f.v.ap.mode) == PlaneMode.LOITER
    finally:
        forever.set()
        with contextlib.suppress(Exception):  # the session may be half-closed by the test's hang
            real_close()


def test_the_watchdog_ends_a_stuck_process() -> None:
    """Once stopped, vl-onboard ends within EXIT_BOUND_S whatever hangs: a process whose main
    thread blocks for good after the watchdog is armed exits with status 4 at the bound."""
    import time

    code = ("import threading; from onboard.adapters import cli; cli._watchdog(0.5); "
            "threading.Event().wait()")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20, cwd=ROOT)
    took = time.monotonic() - t0
    assert r.returncode == 4 and "exiting now" in r.stderr, r.stderr
    assert 0.5 <= took <= 5.0, took


def _second_daemon(f: Flight, tmp: Path, conf_connect: str) -> tuple[subprocess.Popen[str], Path]:
    """Another vl-onboard for sysid 1 on the same aircraft, on the first one's Zenoh network."""
    conf = tmp / "zenoh2.json5"
    conf.write_text(loopback_config_text([f"tcp/127.0.0.1:{free_ports(1)[0]}"], [conf_connect]))
    logs = tmp / "logs2"
    proc = subprocess.Popen(
        vl_onboard(MISSION, f.h.swarm.vehicle(1).port, 1, f.key, conf, logs),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    return proc, logs


def test_a_second_daemon_on_a_sysid_already_flown_refuses_and_the_first_reports_it(flight: Flight,
                                                                                   tmp_path: Path) -> None:
    """Started while another vl-onboard flies sysid 1: it hears that one's states on its own
    sysid and refuses in one line before sending a command; the first flies on and reports the
    duplicate (its Status's Health.DUPLICATE, shown by vl-gcs status as not ready)."""
    f = flight
    f.in_phase_1()

    def taking_control() -> tuple[int, ...]:
        st = f.v.stats
        return (st.received_by_type.get("PARAM_SET", 0),
                *(st.commands.get(c, 0) for c in (MavCmd.DO_SET_MODE, MavCmd.COMPONENT_ARM_DISARM,
                                                  MavCmd.DO_REPOSITION)))

    before = f.call(taking_control)
    second, _ = _second_daemon(f, tmp_path, f.endpoint)
    try:
        _, err = second.communicate(timeout=60)
    finally:
        if second.poll() is None:
            second.kill()
    assert second.returncode == 1, err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("vl-onboard:")]
    assert len(lines) == 1 and "already flown by another vl-onboard" in lines[0], err
    assert "Traceback" not in err
    f.alive()
    assert f.mode() == PlaneMode.GUIDED  # the first still flies it
    # Nothing the second sent changed the aircraft: no PARAM_SET, no mode, arming or reposition.
    assert f.call(taking_control) == before
    f.wait(lambda: any("duplicate sysid 1" in e for e in f.events()), 20, "the first daemon reports the twin")


def test_two_daemons_started_together_on_one_sysid_both_stop(tmp_path: Path) -> None:
    """Two vl-onboard started together on one aircraft, whose Zenoh link comes up only once both
    have taken control (so that neither hears the other at its start-up listen, as when they
    start within a few tenths of a second). Each then hears the other on its own sysid, neither
    can tell which came first, and both stop in one line: no two controllers fly on side by
    side, and the aircraft, no longer heartbeated, is left to its GCS failsafe (RTL)."""
    base = free_ports(1)[0]
    h = start_in_thread(Swarm(1, base_port=base, speedup=TWIN_SPEEDUP, params=FAILSAFE_PARAMS))
    v = h.swarm.vehicle(1)
    key = tmp_path / "swarm.key"
    write_key_file(key)
    ports = free_ports(2)
    relays = [TcpRelay(p) for p in ports]  # relays[i] leads to daemon i's listener
    for r in relays:
        r.cut()
    procs: list[subprocess.Popen[str]] = []
    outs = [tmp_path / f"d{i}.out" for i in (0, 1)]
    try:
        for i in (0, 1):
            conf = tmp_path / f"zenoh{i}.json5"
            conf.write_text(loopback_config_text([f"tcp/127.0.0.1:{ports[i]}"], [relays[1 - i].endpoint]))
            procs.append(subprocess.Popen(vl_onboard(MISSION, base, 1, key, conf, tmp_path / f"logs{i}"),
                                          stdout=outs[i].open("w"), stderr=subprocess.STDOUT, cwd=ROOT,
                                          env=dict(os.environ, PYTHONUNBUFFERED="1")))
        wait_until(lambda: all("vl-onboard up" in o.read_text() for o in outs), 30, "both daemons in control",
                   check=lambda: [p.poll() for p in procs] == [None, None] or pytest.fail(
                       "a daemon exited:\n" + "\n".join(o.read_text()[-1500:] for o in outs)))
        # Armed and taking off, so that what the aircraft is left to is its failsafe in flight.
        wait_until(lambda: h.call(lambda: v.ap.armed), 40 / TWIN_SPEEDUP + 5, "the aircraft armed")
        for r in relays:
            r.restore()
        wait_until(lambda: all(p.poll() is not None for p in procs), 15, "both daemons stopped")
        stopped_at, sent = h.swarm.now, h.call(lambda: dict(v.stats.commands))
        for p, o in zip(procs, outs, strict=True):
            text = o.read_text()
            lines = [ln for ln in text.splitlines() if ln.startswith("vl-onboard:")]
            assert p.returncode == 1 and len(lines) == 1 and "started at the same time" in lines[0], text[-2000:]
            assert "Traceback" not in text
        wait_until(lambda: h.call(lambda: int(v.ap.mode)) == PlaneMode.RTL, 40 / TWIN_SPEEDUP + 5,
                   "RTL by the GCS failsafe")
        assert h.swarm.now - stopped_at <= FAILSAFE_PARAMS["FS_LONG_TIMEOUT"] + 5.0
        assert h.call(lambda: dict(v.stats.commands)) == sent  # nothing commands it any more
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for r in relays:
            r.close()
        h.stop()
