"""The daemon's failsafes in lockstep: its supervisor (onboard/agent/supervisor.py) meets each
daemon-side fault (sitl.faults.DaemonFault) in sitl/sim.py as vl-onboard would, against the
stub autopilot with its GCS failsafe set as the daemon's preflight requires (FS_GCS_ENABL 1,
FS_LONG_ACTN 1 = RTL, FS_LONG_TIMEOUT 5 s).

Their real-process twins, a daemon and a stub over MAVLink and Zenoh at 10x:
tests/onboard/adapters/test_onboard_failsafes.py. Here no socket and no clock: the same
decisions, deterministic, in seconds.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import replace
from typing import Any

import pytest
from support import PAPER

from onboard.agent.phases import Phase
from onboard.mission import Mission, OnStop, load
from protocol.ardupilot import MavCmd, PlaneMode
from sitl.faults import DaemonFault, DaemonFaultKind
from sitl.sim import FAILSAFE_PARAMS, GCS_SYSID, TICK, Daemon, SimConfig, Simulation

K = DaemonFaultKind
TIMEOUT = FAILSAFE_PARAMS["FS_LONG_TIMEOUT"]
GUIDED_CHANGE = (MavCmd.GUIDED_CHANGE_SPEED, MavCmd.GUIDED_CHANGE_ALTITUDE, MavCmd.GUIDED_CHANGE_HEADING)


class Spy(Simulation):
    """A simulation that notes what each autopilot got from its daemon, and when."""

    def __init__(self, mission: Mission, cfg: SimConfig) -> None:
        super().__init__(mission, cfg)
        self.sent: dict[int, list[tuple[float, int]]] = {a.sysid: [] for a in self.agents}  # (t, MAV_CMD; 0 a roll)
        self.beats: dict[int, list[float]] = {a.sysid: [] for a in self.agents}
        self.published: dict[int, list[float]] = {a.sysid: [] for a in self.agents}
        for a in self.agents:
            ap, sysid = a.ap, a.sysid
            ap.handle_command = functools.partial(self._spy_command, ap.handle_command, sysid)  # type: ignore[method-assign]
            ap.force_roll = functools.partial(self._roll, ap.force_roll, sysid)  # type: ignore[method-assign]
            ap.gcs_heartbeat = functools.partial(self._beat, ap.gcs_heartbeat, sysid)  # type: ignore[method-assign]

    def _spy_command(self, real: Any, sysid: int, command: int, params: tuple[float, ...], **kw: Any) -> int:
        self.sent[sysid].append((kw["now"], int(command)))
        return int(real(command, params, **kw))

    def _roll(self, real: Any, sysid: int, roll: float) -> None:
        self.sent[sysid].append((self._by_sysid[sysid].ap.now, 0))
        real(roll)

    def _beat(self, real: Any, sysid: int, gcs: int, now: float) -> None:
        assert gcs == GCS_SYSID
        self.beats[sysid].append(now)
        real(gcs, now)

    def _publish(self, now: float, a: Any, *rest: Any) -> None:
        self.published[a.sysid].append(now)
        super()._publish(now, a, *rest)

    # ---------------------------------------------------------------- reading the flight
    def start(self, i: int = 0) -> float:
        t = self._fault_start[i]
        assert t is not None, "the fault never started"
        return t

    def modes(self, sysid: int, since: float = 0.0) -> list[tuple[float, PlaneMode]]:
        return [(round(t, 2), PlaneMode(m)) for t, m in self._by_sysid[sysid].ap.modes if t >= since - 1e-6]

    def events(self, sysid: int) -> list[tuple[float, str]]:
        return [(e["t"], e["text"]) for e in self.record.events if e["sysid"] == sysid]


def fly(faults: tuple[DaemonFault, ...], max_time: float, mission: Mission | None = None) -> Spy:
    sim = Spy(mission or load(PAPER), SimConfig(n=3, seed=0, max_time=max_time, faults=faults))
    sim.run()
    return sim


def gaps(ts: list[float]) -> list[float]:
    return [b - a for a, b in itertools.pairwise(ts)]


def text_times(sim: Spy, sysid: int, text: str) -> list[float]:
    return [t for t, e in sim.events(sysid) if e == text]


def test_without_a_fault_the_heartbeats_hold_the_gcs_failsafe_off() -> None:
    """The control: the sim's autopilots have the GCS failsafe on, fed at 1 Hz by the supervisors."""
    sim = fly((), 120.0)
    for a in sim.agents:
        beats = sim.beats[a.sysid]
        # 1 Hz of the autopilot's time, on the 10 Hz tick grid: 1.0 s apart, or a tick more.
        assert len(beats) >= 108 and max(gaps(beats)) <= 1.0 + TICK + 1e-6
        assert not a.ap.failsafe and PlaneMode.RTL not in [m for _, m in sim.modes(a.sysid)]
        assert a.ap.mode == PlaneMode.GUIDED and a.last is not None and a.last.decision.phase >= Phase.WAIT


@functools.cache
def _telemetry_loss() -> Spy:
    # 8 s without its autopilot's telemetry, 5 s into Phase 3: agent 2 goes deaf (the link is cut both ways).
    return fly((DaemonFault(K.TELEMETRY_LOSS, sysid=2, at=5.0, phase=Phase.FORMATION, duration=8.0),), 330.0)


def test_telemetry_lost_in_phase_3_leaves_the_aircraft_to_the_autopilots_failsafe() -> None:
    sim = _telemetry_loss()
    t0 = sim.start()
    t1 = t0 + 8.0
    assert not [c for t, c in sim.sent[2] if t0 <= t < t1]  # not a command, not a roll while deaf
    assert not [t for t in sim.beats[2] if t0 <= t < t1]  # nor a heartbeat
    last_hb = max(t for t in sim.beats[2] if t < t0)
    assert t0 - last_hb <= 1.0 + TICK + 1e-6
    # The supervisor calls it lost after autopilot.telemetry_timeout (2 s) of silence...
    lost = text_times(sim, 2, "telemetry lost: not commanding")
    assert len(lost) == 1 and 2.0 < lost[0] - (t0 - 0.1) <= 2.1 + 1e-9
    # ...and the autopilot, its heartbeats gone, goes home FS_LONG_TIMEOUT after the last one.
    modes = sim.modes(2, since=t0)
    assert modes and modes[0][1] == PlaneMode.RTL, modes
    assert TIMEOUT < modes[0][0] - last_hb <= TIMEOUT + 1.0
    # The telemetry back, the daemon respects the failsafe's RTL: no GUIDED setpoint follows.
    assert text_times(sim, 2, "telemetry back") == [pytest.approx(t1, abs=0.11)]
    assert not [c for t, c in sim.sent[2] if t >= t0 and c in (0, *GUIDED_CHANGE)]
    assert [m for _, m in modes] == [PlaneMode.RTL] and sim.agents[1].ap.mode == PlaneMode.RTL
    # The others fly on, apart.
    for sysid in (1, 3):
        assert sim.modes(sysid, since=t0) == [] and sim._by_sysid[sysid].ap.mode == PlaneMode.GUIDED
        assert max(gaps([t for t in sim.beats[sysid] if t0 - 1.5 <= t < t1 + 1.5])) <= 1.0 + TICK + 1e-6
    assert sim.record.min_separation() >= 10.0


def test_a_gps_loss_hands_over_to_loiter_and_stays_there() -> None:
    sim = fly((DaemonFault(K.GPS_LOSS, sysid=1, at=5.0, phase=Phase.WAIT, duration=10.0),), 140.0)
    t0 = sim.start()
    modes = sim.modes(1, since=t0)
    assert modes and modes[0][1] == PlaneMode.LOITER and modes[0][0] - t0 <= 2.0, modes
    assert modes[0][0] - t0 <= 0.1 + 1e-9  # asked at the first tick without a fix
    assert len(text_times(sim, 1, "position invalid: LOITER")) == 1  # once: LOITER was taken
    # No state without a position goes to the peers; with the fix back, it does again.
    assert not [t for t in sim.published[1] if t0 <= t < t0 + 10.0]
    assert [t for t in sim.published[1] if t >= t0 + 10.0]
    # The fix back after 10 s, the daemon respects LOITER rather than fighting for GUIDED, and
    # its heartbeats (still ticking) hold the GCS failsafe off.
    assert [m for _, m in modes] == [PlaneMode.LOITER] and not sim.agents[0].ap.failsafe
    assert not [c for t, c in sim.sent[1] if t > modes[0][0] and c in GUIDED_CHANGE]


@pytest.mark.parametrize("on_stop", [OnStop.RTL, OnStop.LOITER])
def test_a_daemon_crash_leaves_the_aircraft_in_the_stop_mode(on_stop: OnStop) -> None:
    m = load(PAPER)
    m = replace(m, safety=replace(m.safety, on_stop=on_stop))
    sim = fly((DaemonFault(K.CRASH, sysid=3, at=5.0, phase=Phase.WAIT),), 110.0, m)
    t0 = sim.start()
    name = "RTL" if on_stop == OnStop.RTL else "LOITER"
    assert text_times(sim, 3, f"daemon stopping: {name}") == [pytest.approx(t0, abs=1e-6)]
    modes = sim.modes(3, since=t0)
    assert modes[0] == (pytest.approx(t0, abs=0.01), PlaneMode[name]), modes
    # Confirmed at the next tick, then the daemon is gone: not a command or a heartbeat more.
    assert sim._by_sysid[3].daemon is Daemon.GONE
    assert [c for t, c in sim.sent[3] if t >= t0] == [MavCmd.DO_SET_MODE]
    assert not [t for t in sim.beats[3] if t >= t0]
    last_hb = max(sim.beats[3])
    if on_stop == OnStop.RTL:
        assert [m for _, m in modes] == [PlaneMode.RTL]
    else:  # LOITER, then the GCS failsafe's RTL FS_LONG_TIMEOUT after the last heartbeat (as ArduPlane)
        assert [m for _, m in modes] == [PlaneMode.LOITER, PlaneMode.RTL]
        assert TIMEOUT < modes[1][0] - last_hb <= TIMEOUT + 1.0
    for sysid in (1, 2):
        assert sim._by_sysid[sysid].ap.mode == PlaneMode.GUIDED


def test_a_daemon_killed_leaves_the_aircraft_to_the_gcs_failsafes_rtl() -> None:
    sim = fly((DaemonFault(K.KILL, sysid=2, at=5.0, phase=Phase.WAIT),), 110.0)
    t0 = sim.start()
    assert not [t for t, _ in sim.sent[2] if t >= t0] and not [t for t in sim.beats[2] if t >= t0]
    modes = sim.modes(2, since=t0)
    last_hb = max(sim.beats[2])
    assert [m for _, m in modes] == [PlaneMode.RTL] and sim.agents[1].ap.failsafe, modes
    assert TIMEOUT < modes[0][0] - last_hb <= TIMEOUT + 1.0 and modes[0][0] - t0 <= TIMEOUT + 1.0
    assert not text_times(sim, 2, "daemon stopping: LOITER")  # killed: nothing asked


def test_an_operator_abort_rtl_sends_every_aircraft_home() -> None:
    sim = fly((DaemonFault(K.ABORT_RTL, at=5.0, phase=Phase.TRANSITION),), 170.0)
    t0 = sim.start()
    epoch = int(sim.record.events[[e["text"].startswith("operator abort --rtl") for e in sim.record.events]
                                  .index(True)]["text"].split("epoch ")[1].rstrip(")"))
    for a in sim.agents:
        modes = sim.modes(a.sysid, since=t0)
        assert [m for _, m in modes] == [PlaneMode.RTL] and modes[0][0] - t0 <= 0.1 + 1e-9, modes
        assert text_times(sim, a.sysid, f"operator abort_rtl epoch {epoch}") == [pytest.approx(t0, abs=0.01)]
        # The phase manager's abort (back to Phase 1 in the new epoch), and no setpoint after the RTL.
        assert a.last is not None and (a.last.decision.phase, a.last.decision.epoch) == (Phase.WAIT, epoch)
        assert not [c for t, c in sim.sent[a.sysid] if t > modes[0][0] and c in (0, *GUIDED_CHANGE)]
        assert not a.ap.failsafe  # they still tick and heartbeat: home on the operator's word


def test_a_clock_jump_is_reported_and_the_agent_keeps_ticking() -> None:
    # A day ahead for 8 s (believed after 5 s, then back), and an hour back for 3 s (never believed).
    sim = fly((DaemonFault(K.CLOCK_JUMP, sysid=1, at=5.0, phase=Phase.WAIT, duration=8.0, step=86400.0),
               DaemonFault(K.CLOCK_JUMP, sysid=1, at=25.0, phase=Phase.WAIT, duration=3.0, step=-3600.0)), 150.0)
    t0, t1 = sim.start(0), sim.start(1)
    ev = [(round(t - t0, 1), e) for t, e in sim.events(1) if "clock" in e]
    assert ev == [(0.0, "autopilot clock jumped +86400 s"), (5.0, "clock re-based +86400 s"),
                  (8.0, "autopilot clock jumped -86400 s"), (13.0, "clock re-based -86400 s"),
                  (round(t1 - t0, 1), "autopilot clock jumped -3600 s")]
    # Every tick, and a heartbeat a second (the steady clock, which no jump moves), throughout.
    ticks = [r[0] for r in sim.record.ticks if r[1] == 1 and t0 - 1.0 <= r[0] <= t1 + 10.0]
    assert ticks[0] <= t0 - 0.9 and ticks[-1] >= t1 + 9.9 and max(gaps(ticks)) <= TICK + 1e-6
    beats = [t for t in sim.beats[1] if t0 - 1.5 <= t <= t1 + 10.0]
    assert beats[0] <= t0 and beats[-1] >= t1 + 8.9 and max(gaps(beats)) <= 1.0 + TICK + 1e-6
    assert sim.modes(1, since=t0) == [] and sim.agents[0].ap.mode == PlaneMode.GUIDED


def test_bad_faults_are_refused() -> None:
    with pytest.raises(ValueError, match="sysid 0"):
        DaemonFault(K.KILL)
    with pytest.raises(ValueError, match="duration"):
        DaemonFault(K.GPS_LOSS, sysid=1, duration=0.0)
    with pytest.raises(ValueError, match="step"):
        DaemonFault(K.CLOCK_JUMP, sysid=1)
    with pytest.raises(ValueError, match="not in the team"):
        Simulation(load(PAPER), SimConfig(faults=(DaemonFault(K.KILL, sysid=9),)))
