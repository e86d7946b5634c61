"""The daemon's loop: telemetry in, the core's decision, GUIDED commands and our state out.

The loop is driven by the autopilot's telemetry, not by a wall-clock timer: each new
GLOBAL_POSITION_INT (asked for at 10 Hz of the autopilot's time) is one tick, so the daemon
runs at the autopilot's pace under the SITL's speedup as in flight. What it does per tick is
:meth:`onboard.agent.core.AgentCore.step`, the same call the lockstep simulator makes.

Failsafes that are the daemon's (the phase manager handles lost peers and N):

* telemetry silent for ``autopilot.telemetry_timeout`` s (wall clock: the autopilot's own
  clock is what stopped) -> no commands and no heartbeats, an event and a warning, until it
  comes back: a companion that cannot hear its aircraft is not flying it, and its silence lets
  the autopilot's GCS failsafe act if the loss lasts (else the last heading hold flies on);
* position invalid (GPS lost, estimator without origin) while we fly GUIDED -> LOITER;
* every peer lost -> the core flies on as a team of one; we report it;
* SIGINT/SIGTERM -> LOITER if we were flying it, then a clean exit;
* our own heartbeat to the autopilot, from MAV_GCS_SYSID: if this process dies, ArduPlane's
  GCS failsafe (FS_GCS_ENABL, FS_LONG_TIMEOUT, FS_LONG_ACTN = 1) brings the aircraft home.
  Those parameters are read at start-up, before anything that changes the aircraft, and a
  failsafe that would not act refuses the start (:mod:`onboard.agent.preflight`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.adapters.mavlink_link import STREAMS, LinkConfig, MavlinkLink
from onboard.adapters.peers import PeerLink, PeerLinkConfig, team_of
from onboard.adapters.telemetry import TelemetryFusion
from onboard.adapters.ticklog import TICK_COLUMNS, tick_row
from onboard.agent import preflight
from onboard.agent.core import AgentCore, Tick
from onboard.agent.interface import Action, AttitudeTarget, OwnState, set_mode
from onboard.agent.phases import CommandKind, EventKind, Flag, Kinematics, OperatorCommand, PeerState, Phase
from onboard.mission import Mission
from protocol.ardupilot import MavCmd, MavResult, PlaneMode
from protocol.errors import VlswarmError
from protocol.keyspace import state_key
from protocol.messages import CommandCode, EventCode, Health
from protocol.shared.zenoh_session import ZenohSettings

log = logging.getLogger("vlswarm.onboard")

TICK_MIN = 0.09  # s of autopilot time: a faster position stream is not a faster loop
# s (wall) without a tick after which no heartbeat goes to the autopilot: the controller is
# not flying it, so its GCS failsafe (FS_LONG_TIMEOUT) must be free to take over.
HEARTBEAT_TICK_S = 2.0
CLOSE_S = 1.5  # s (wall) the Zenoh session is given to close
# s (wall) from the stop (signal or failure) to the process's end whatever hangs: the 3 s of
# LOITER's confirmation, the clean-up, and a margin.
EXIT_BOUND_S = 6.0
TWIN_LISTEN_S = 1.5  # s (wall) listening for a daemon already flying our sysid before taking control
TWIN_COUNT = 3  # its states seen within 5 s: one stray capture is not a twin


# The phase manager's events as published. Being left alone changes the law flown (alone, an
# agent holds or is its own VL), so it goes out as a phase change, as the phase changes do.
_EVENT_CODES = {EventKind.PHASE: EventCode.PHASE_CHANGE, EventKind.ALONE: EventCode.PHASE_CHANGE}


class DaemonError(VlswarmError):
    """The daemon cannot start (no autopilot, wrong sysid, ...); the message says why."""


class PreflightError(DaemonError):
    """The autopilot's parameters would leave a fly-away (or contradict the mission): not started."""


PARAM_READ_S = 10.0  # s (wall) to read the preflight parameters, within connect_timeout


@dataclass(frozen=True)
class DaemonConfig:
    mission: Mission
    link: LinkConfig
    key: bytes
    sysid: int | None = None  # None: the autopilot's, from its heartbeat
    zenoh: ZenohSettings | None = None
    log_dir: Path | None = None
    connect_timeout: float = 60.0  # s (wall) to connect, hear a heartbeat and a position
    heartbeat_s: float = 1.0  # our heartbeat to the autopilot, s of its time
    status_s: float = 1.0  # our Status to the operator, s of the autopilot's time
    allow_no_failsafe: bool = False  # fly although the autopilot's GCS failsafe would not act (loud warnings)


class AutopilotClock:
    """The autopilot's UNIX time between its messages, advanced at its rate.

    Peers' states are judged for age against it, so it must run at the autopilot's rate
    (the SITL's speedup) rather than the wall clock's. Its messages reach us late by a varying
    delay (ArduPlane SITL writes its streams in bursts of its scheduler loop): reading the time
    off the last message alone made the clock, and with it every peer's age, jitter by tens of
    milliseconds, half a metre of extrapolated position at 15 m/s. The mapping is that of the
    least-delayed message of the last ``window`` ones: t = a + rate·wall, a = max(t_i - rate·w_i).
    """

    def __init__(self, window: int = 300) -> None:
        self._samples: deque[tuple[float, float]] = deque(maxlen=window)  # (wall, autopilot t)
        self._a: float | None = None
        self._rate = 1.0

    def observe(self, wall: float, t: float) -> None:
        s = self._samples
        if s and t < s[-1][1] - 1.0:  # the autopilot's clock went back: start again
            s.clear()
        s.append((wall, t))
        (w0, t0), (w1, t1) = s[0], s[-1]
        rate = (t1 - t0) / (w1 - w0) if w1 - w0 > 0.2 and t1 > t0 else 1.0
        if len(s) >= 10:
            # The rate too from the least-delayed message of each half of the window: the
            # first and last messages' own delays would tilt it by their difference.
            half = len(s) // 2
            items = list(s)
            wa, ta = max(items[:half], key=lambda x: x[1] - rate * x[0])
            wb, tb = max(items[half:], key=lambda x: x[1] - rate * x[0])
            if wb - wa > 0.2 and tb > ta:
                rate = (tb - ta) / (wb - wa)
        self._rate = rate
        self._a = max(ti - rate * wi for wi, ti in s)

    def reset(self) -> None:
        """Forget the mapping: the autopilot's clock was re-based (a rate across the step is no rate)."""
        self._samples.clear()
        self._a = None
        self._rate = 1.0

    def rate(self) -> float:
        return self._rate

    def now(self, wall: float | None = None) -> float:
        if not self._samples or self._a is None:
            return time.time()
        wall = time.monotonic() if wall is None else wall
        w1 = self._samples[-1][0]
        # Extrapolate at most a second of wall time: past that the telemetry is lost anyway.
        return self._a + self._rate * min(wall, w1 + 1.0)


@dataclass
class Stats:
    ticks: int = 0
    commands: int = 0
    nacks_by_command: dict[int, int] = field(default_factory=dict)  # arming is refused until pre-arm passes
    acks: int = 0
    telemetry_losses: int = 0
    latency_ms: deque = field(default_factory=lambda: deque(maxlen=20000))

    @property
    def nacks(self) -> int:
        return sum(self.nacks_by_command.values())

    def latency(self) -> dict[str, float]:
        if not self.latency_ms:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
        a = np.array(self.latency_ms)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max()), "n": int(a.size)}


def _within(seconds: float, fn: Any) -> bool:
    """Run ``fn`` in a daemon thread; False if it has not returned within ``seconds`` (it is
    left behind: the process exits without joining it)."""
    done = threading.Event()
    errors: list[BaseException] = []

    def call() -> None:
        try:
            fn()
        except Exception as e:  # reported here, not lost in a thread nobody joins
            errors.append(e)
        finally:
            done.set()

    threading.Thread(target=call, name="vl-close", daemon=True).start()
    if not done.wait(seconds):
        return False
    if errors:
        log.error("closing: %s", errors[0])
    return True


class Daemon:
    """One agent's companion process. ``run()`` returns the exit status."""

    def __init__(self, cfg: DaemonConfig, stop: threading.Event | None = None) -> None:
        self.cfg = cfg
        self.mission = cfg.mission
        self.stop = stop or threading.Event()
        self.link = MavlinkLink(cfg.link)
        self.fusion = TelemetryFusion(cfg.mission.origin, cfg.sysid, envelope=cfg.mission.envelope)
        self.clock = AutopilotClock()
        self.stats = Stats()
        self.core: AgentCore | None = None
        self.peers: PeerLink | None = None
        self.sysid = cfg.sysid or 0
        self.last_tick: Tick | None = None
        self.last_own: OwnState | None = None
        self._last_tick_t = -math.inf
        self._last_tick_wall = -math.inf
        self._last_hb_t = -math.inf
        self._last_hb_wall = -math.inf
        self._last_status_t = -math.inf
        self._last_status_wall = -math.inf
        self._last_loiter_wall = -math.inf
        self._telemetry_lost = False
        self._alone = False
        self._rtl_requested = False
        self._phases: list[list[float]] = []
        self._tick_file: Any = None
        self._tick_writer: Any = None
        self._event_file: Any = None
        self._param_echo: dict[str, float] | None = None
        self._mode_requested: int | None = None
        self.hung = False  # a clean-up step did not finish in time: the process must not wait on it
        self._passive = False  # another daemon flies our sysid: not a command, not a heartbeat more
        self._twin_seen = False
        self._twin_checked = -math.inf
        self._preflight: preflight.Verdict | None = None

    # ------------------------------------------------------------------ start-up
    def _start(self) -> None:
        cfg, m = self.cfg, self.mission
        deadline = time.monotonic() + cfg.connect_timeout
        try:
            self.link.connect(deadline)
        except ConnectionError as e:
            raise DaemonError(str(e)) from e
        log.info("connected to %s; waiting for the autopilot's heartbeat", self.link.url)
        self._wait(lambda: self.fusion.mode is not None, deadline, "no autopilot heartbeat")
        sysid = self.fusion.sysid
        assert sysid is not None
        if sysid not in m.team.sysids:
            raise DaemonError(f"autopilot sysid {sysid} is not in the mission's team.sysids {list(m.team.sysids)}")
        self.sysid = sysid
        # Before anything that changes the aircraft (stream requests, PARAM_SET, mode, arming):
        # would the autopilot's own failsafe save it if this process died?
        params = self.link.read_params(sysid, preflight.PREFLIGHT_PARAMS,
                                       min(deadline, time.monotonic() + PARAM_READ_S),
                                       on_message=lambda msg: self.fusion.feed(msg, time.monotonic()))
        self._preflight = preflight.check(params, m, cfg.link.source_system, cfg.allow_no_failsafe)
        if self._preflight.refusal is not None:
            raise PreflightError(f"autopilot sysid {sysid}: {self._preflight.refusal}")
        log.info("sysid %d: %s", sysid, self._preflight.summary)
        self.link.heartbeat()
        self.link.request_streams(sysid)
        asked = time.monotonic()

        def ready() -> bool:
            nonlocal asked
            if time.monotonic() - asked > 3.0:  # a request lost on a busy link: ask again
                self.link.request_streams(sysid)
                asked = time.monotonic()
            return self.fusion.ready

        self._wait(ready, deadline, "no position and SYSTEM_TIME from the autopilot")
        self.core = AgentCore(m, sysid)
        self.peers = PeerLink(
            PeerLinkConfig(swarm=m.team.name, sysid=sysid, team=team_of(m.team.sysids), zenoh=cfg.zenoh,
                           stale_s=m.peers.timeout, max_clock_offset_s=m.peers.max_clock_offset,
                           warn_clock_offset_s=m.peers.warn_clock_offset),
            cfg.key, clock=self.clock.now,
        )
        self.peers.open()
        # Before anything that changes the aircraft: is another vl-onboard already flying it?
        self._refuse_if_twin()
        if not self.fusion.flying():
            # TKOFF_ALT is above home, which only a valid position tells (ArduPlane reports 0 before).
            self._wait(lambda: self.fusion.position_valid() and self.fusion.home_amsl is not None, deadline,
                       "no valid position and home (GPS fix, EKF origin, HOME_POSITION)")
            home_amsl = self.fusion.home_amsl
            assert home_amsl is not None
            # TKOFF_ALT is above home; layers are above the origin.
            self._set_takeoff_altitude(m.origin.alt + m.altitude_of(sysid) - home_amsl, deadline)
        if cfg.log_dir is not None:
            cfg.log_dir.mkdir(parents=True, exist_ok=True)
            self._tick_file = (cfg.log_dir / f"ticks-{sysid}.csv").open("w", newline="")
            self._tick_writer = csv.writer(self._tick_file)
            self._tick_writer.writerow(TICK_COLUMNS)
            self._event_file = (cfg.log_dir / f"events-{sysid}.jsonl").open("w")
        self._event(EventCode.INFO, f"vl-onboard up, sysid {sysid}")
        for w in self._preflight.warnings:
            self._event(EventCode.WARNING, w)

    def _refuse_if_twin(self) -> None:
        """Listen TWIN_LISTEN_S for states on our own sysid that we did not send: a daemon
        started second onto a sysid already flown refuses before its first command."""
        peers = self.peers
        assert peers is not None
        until = time.monotonic() + TWIN_LISTEN_S
        twin: list[int | None] = [None]

        def heard() -> bool:
            twin[0] = peers.twin(count=TWIN_COUNT)
            return twin[0] is not None or time.monotonic() >= until

        self._wait(heard, until + 5.0, "listening for a twin")
        if twin[0] is not None:
            self._passive = True
            # Tell the twin, so that it reports the duplicate to the operator: a few of our own
            # states (their low seqs are refused as replays by everyone else).
            p = self.fusion.position
            for _ in range(TWIN_COUNT + 2):
                peers.publish_state(lat=p.lat if p else 0.0, lon=p.lon if p else 0.0, alt=p.alt if p else 0.0,
                                    vn=0.0, ve=0.0, vd=0.0, phase=0, epoch=0,
                                    time_s=self.fusion.time() if self.fusion.unix_minus_boot is not None else None)
                # Spaced, and the session kept open a moment: Zenoh batches puts, and closing
                # at once could drop them.
                gap = time.monotonic() + 0.1
                self._wait(lambda g=gap: time.monotonic() >= g, gap + 5.0, "telling the twin")
            raise DaemonError(
                f"sysid {self.sysid} is already flown by another vl-onboard (its states are on "
                f"{state_key(self.mission.team.name, self.sysid)}): not taking control")

    def _check_twin(self, wall: float) -> None:
        """In flight, once a second: another daemon publishing our sysid. The later one (the
        lower seq: both count up from their start) stops commanding and exits without touching
        the aircraft; the earlier one flies on and tells the operator (Health.DUPLICATE)."""
        if self.peers is None or wall - self._twin_checked < 1.0:
            return
        self._twin_checked = wall
        other = self.peers.twin(count=TWIN_COUNT)
        if other is None or self._twin_seen:
            return
        self._twin_seen = True
        ours = self.peers.seq
        if other > ours:
            self._passive = True
            self._event(EventCode.WARNING, f"duplicate sysid {self.sysid}: another vl-onboard started earlier "
                                           f"(seq {other} > ours {ours}): this one stops commanding")
            self.stop.set()
        else:
            self._event(EventCode.WARNING, f"duplicate sysid {self.sysid}: another vl-onboard publishes it "
                                           f"(seq {other} < ours {ours}): it must stop; flying on")

    def _set_takeoff_altitude(self, layer: float, deadline: float) -> None:
        """TKOFF_ALT = our layer: each aircraft climbs to its own altitude before it heads for WP0.

        With one TKOFF_ALT for the whole team the aircraft would converge on WP0's circle while
        still climbing through each other's layers.
        """
        # ArduPlane's TKOFF_ALT is an INT16 (59.9 reads back as 59): ask for whole metres, and
        # round up, so that the climb never stops short of the layer.
        layer = float(math.ceil(layer - 0.05))
        seen: dict[str, float] = {}
        asked = -math.inf

        def echoed() -> bool:
            nonlocal asked
            if time.monotonic() - asked > 1.0:  # PARAM_SET is not acked: resend until PARAM_VALUE echoes it
                self.link.set_param(self.sysid, "TKOFF_ALT", layer)
                asked = time.monotonic()
            return abs(seen.get("TKOFF_ALT", math.nan) - layer) < 0.5

        self._param_echo = seen
        try:
            self._wait(echoed, min(deadline, time.monotonic() + 10.0), f"TKOFF_ALT = {layer:.0f} not confirmed",
                       within=10.0)
        finally:
            self._param_echo = None
        log.info("sysid %d: TKOFF_ALT = %.0f m above home (its layer)", self.sysid, layer)

    def _wait(self, cond: Any, deadline: float, what: str, within: float | None = None) -> None:
        while not cond():
            if self.stop.is_set():
                raise DaemonError("stopped while starting")
            if time.monotonic() >= deadline:
                limit = self.cfg.connect_timeout if within is None else within
                raise DaemonError(f"{what} on {self.link.url} within {limit:.0f} s")
            msg = self.link.recv(0.2)
            if msg is not None:
                if msg.get_type() == "PARAM_VALUE" and self._param_echo is not None:
                    self._param_echo[msg.param_id] = float(msg.param_value)
                self.fusion.feed(msg, time.monotonic())
                if self.fusion.position is not None and self.fusion.unix_minus_boot is not None:
                    self.clock.observe(time.monotonic(), self.fusion.time())
            # Not a word to an autopilot outside the team: a heartbeat would arm its GCS failsafe.
            heard = self.fusion.mode is not None and self.fusion.sysid in self.mission.team.sysids
            if heard and time.monotonic() - self._last_hb_wall >= 1.0:
                self._last_hb_wall = time.monotonic()
                self.link.heartbeat()

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        try:
            self._start()
        except DaemonError:
            self._close()
            raise
        try:
            while not self.stop.is_set():
                msg = self.link.recv(0.05)
                wall = time.monotonic()
                if msg is not None and self._handle(msg, wall):
                    t0 = time.perf_counter()
                    if self._tick(wall):
                        self.stats.latency_ms.append((time.perf_counter() - t0) * 1e3)
                self._housekeeping(wall)
            self._shutdown()
        except Exception:
            # Whatever broke, the aircraft is not left on our last setpoints: LOITER first
            # (the forced roll would lapse in 3 s anyway), then the error to the operator.
            log.exception("sysid %s: the daemon failed; handing the aircraft to LOITER", self.sysid)
            try:
                self._shutdown()
            except Exception as e:  # the link itself may be what failed
                log.error("sysid %s: LOITER could not be sent: %s", self.sysid, e)
            raise
        finally:
            try:
                self._close()
            except Exception as e:  # a full disk in the summary must not hide the first error
                log.error("sysid %s: closing: %s", self.sysid, e)
        if self._passive:
            raise DaemonError(f"sysid {self.sysid}: another vl-onboard, started earlier, flies this aircraft: "
                              "stopped commanding it")
        return 0

    def _handle(self, msg: Any, wall: float) -> bool:
        mtype = msg.get_type()
        if mtype == "COMMAND_ACK" and msg.get_srcSystem() == self.sysid:
            if msg.result in (MavResult.ACCEPTED, MavResult.IN_PROGRESS):
                self.stats.acks += 1
                if msg.command == MavCmd.DO_SET_MODE and self._mode_requested is not None:
                    # Heartbeats come at 1 Hz: take the accepted mode now, so that no GUIDED
                    # setpoint follows our own switch to RTL or LOITER.
                    self.fusion.mode = self._mode_requested
                    self._mode_requested = None
            else:
                self.stats.nacks_by_command[msg.command] = self.stats.nacks_by_command.get(msg.command, 0) + 1
                log.warning("autopilot refused command %d (MAV_RESULT %d)", msg.command, msg.result)
            return False
        if mtype == "STATUSTEXT" and msg.get_srcSystem() == self.sysid:
            log.info("autopilot: %s", msg.text)
        new_position = self.fusion.feed(msg, wall)
        if new_position:
            jump, step = self.fusion.take_clock_jump(), self.fusion.take_clock_rebase()
            if jump is not None:
                self._event(EventCode.WARNING, f"autopilot clock jumped {jump:+.0f} s")
            if step is not None:
                # The peers' clock follows the autopilot's re-based one; the loop is paced by
                # steady_time, which the step does not move.
                self.clock.reset()
                self._event(EventCode.WARNING, f"clock re-based {step:+.0f} s")
            self.clock.observe(wall, self.fusion.time())
            return self.fusion.steady_time() - self._last_tick_t >= TICK_MIN
        return False

    def _tick(self, wall: float) -> bool:
        assert self.core is not None and self.peers is not None
        own = self.fusion.own_state()
        now = own.t  # the autopilot's UNIX time: the peers' ages, our states' stamps, the logs
        steady = self.fusion.steady_time()  # never jumps: the core's timers and our schedules
        if self._telemetry_lost:
            self._telemetry_lost = False
            self._event(EventCode.INFO, "telemetry back")
        peers = self._peer_states(now)
        tick = self.core.step(steady, own, peers, self._take_command())
        actions = list(tick.actions)
        if self._rtl_requested:
            self._rtl_requested = False
            actions.append(set_mode(PlaneMode.RTL))
        if (not own.position_valid and own.mode == PlaneMode.GUIDED and tick.decision.phase >= Phase.WAIT
                and wall - self._last_loiter_wall >= 2.0):
            # GUIDED overrides fly on blind without a position; LOITER holds on the autopilot's own.
            self._last_loiter_wall = wall
            actions.append(set_mode(PlaneMode.LOITER))
            self._event(EventCode.WARNING, "position invalid: LOITER")
        for a in actions:
            self._send(a)
        self._last_tick_t, self._last_tick_wall = steady, wall
        self.last_tick, self.last_own = tick, own
        self.stats.ticks += 1
        d = tick.decision
        p = self.fusion.position
        assert p is not None
        if own.position_valid:
            # The velocity the laws flew (autopilot.velocity_filter_s), so that peers see the same.
            ve, vn, vd = (tick.vel[0], tick.vel[1], -tick.vel[2]) if tick.vel is not None else (p.ve, p.vn, p.vd)
            self.peers.publish_state(lat=p.lat, lon=p.lon, alt=p.alt, vn=vn, ve=ve, vd=vd, phase=int(d.phase),
                                     epoch=d.epoch, command=self._command_code(d), flags=int(d.flags), time_s=now,
                                     team=d.team_mask or 0, heard=d.heard_mask or 0)
        if not self._phases or self._phases[-1][0] != d.phase:
            self._phases.append([int(d.phase), round(now, 2)])
        for e in d.events:
            self._event(_EVENT_CODES.get(e.kind, EventCode.INFO), e)
        alone = bool(d.flags & Flag.ALONE) and d.phase >= Phase.WAIT
        if alone != self._alone:
            self._alone = alone
            self._event(EventCode.WARNING if alone else EventCode.INFO,
                        "alone: flying as a team of one" if alone else "peers back")
        if self._tick_writer is not None:
            try:
                self._tick_writer.writerow(tick_row(now, self.sysid, own, tick))
            except OSError as e:  # a full disk degrades the log, never the flight
                log.error("sysid %s: tick log stopped: %s", self.sysid, e)
                self._tick_writer = None
        if steady - self._last_hb_t >= self.cfg.heartbeat_s:
            self._last_hb_t, self._last_hb_wall = steady, wall
            self.link.heartbeat()
        if steady - self._last_status_t >= self.cfg.status_s:
            self._last_status_t, self._last_status_wall = steady, wall
            self._publish_status(wall)
        return True

    def _housekeeping(self, wall: float) -> None:
        """What must happen even when telemetry stops: the telemetry failsafe, status to the operator."""
        self._check_twin(wall)
        last = self.fusion.last_rx_wall
        if last is not None and wall - last > self.mission.autopilot.telemetry_timeout and not self._telemetry_lost:
            self._telemetry_lost = True
            self.stats.telemetry_losses += 1
            self._event(EventCode.WARNING, "telemetry lost: not commanding")
        ticking = wall - self._last_tick_wall <= HEARTBEAT_TICK_S
        if not self._telemetry_lost and ticking and wall - self._last_hb_wall >= 5.0:
            # Normally heartbeats follow the autopilot's clock (in _tick); this is the fallback.
            # Deaf, or not ticking (positions stopped while other messages flow), we stay
            # silent: heartbeats would hold off the GCS failsafe of an aircraft we no longer
            # control, leaving it on its last GUIDED overrides.
            self._last_hb_wall = wall
            self.link.heartbeat()
        if self._telemetry_lost and wall - self._last_status_wall >= 1.0:
            self._last_status_wall = wall
            self._publish_status(wall)

    # ------------------------------------------------------------------ peers and commands
    def _peer_states(self, now: float) -> list[PeerState]:
        assert self.peers is not None
        o = self.mission.origin
        out = []
        for sysid, e in self.peers.view(now).items():
            s = e.state
            vn, ve, vd = s.vel_ned
            out.append(PeerState(sysid, Kinematics(o.to_enu(s.lat, s.lon, s.alt), (ve, vn, -vd)), s.phase,
                                 s.epoch, s.flags, max(e.age, 0.0), s.team, s.heard))
        return out

    def _take_command(self) -> OperatorCommand | None:
        assert self.peers is not None
        cmds = self.peers.take_commands()
        if not cmds:
            return None
        c = cmds[-1]  # each advanced the epoch: the last one is the operator's current will
        self._event(EventCode.INFO, f"operator {CommandCode(c.code).name.lower()} epoch {c.epoch}")
        if c.code == CommandCode.GO:
            return OperatorCommand(CommandKind.GO, c.epoch)
        if c.code == CommandCode.ABORT_RTL:
            self._rtl_requested = True
        return OperatorCommand(CommandKind.ABORT, c.epoch)

    def _command_code(self, d: Any) -> int:
        assert self.peers is not None
        info = self.peers.epoch_info()
        if info.epoch == d.epoch:
            return int(info.command)
        return int(CommandCode.GO if d.phase >= Phase.TRANSITION else CommandCode.NONE if d.epoch == 0
                   else CommandCode.ABORT)

    def _send(self, cmd: Action) -> None:
        if isinstance(cmd, AttitudeTarget):
            self.link.send_roll(self.sysid, cmd.roll)  # not a COMMAND: no ACK, refreshed every tick
            return
        if cmd.command == MavCmd.DO_SET_MODE:
            self._mode_requested = int(cmd.params[1])
        if self.link.send_command(self.sysid, cmd):
            self.stats.commands += 1

    def _publish_status(self, wall: float) -> None:
        if self.peers is None:
            return
        f = self.fusion
        tick, own = self.last_tick, self.last_own
        health = 0
        if f.armed:
            health |= Health.ARMED
        if not self._telemetry_lost and f.last_rx_wall is not None:
            health |= Health.TELEMETRY
        if f.position_valid():
            health |= Health.POSITION
        if tick is not None and tick.commanding and not self._telemetry_lost:
            health |= Health.COMMANDING
        if self._alone:
            health |= Health.ALONE
        if self._twin_seen:
            health |= Health.DUPLICATE
        slot = None
        if tick is not None and own is not None and tick.decision.phase >= Phase.WAIT:
            d = tick.decision
            r = float(np.hypot(own.pos[0] - d.vl.pos[0], own.pos[1] - d.vl.pos[1]))
            slot = abs(r - d.setting.r0)
        self.peers.publish_status(
            mode=f.mode, health=health, airspeed=f.airspeed or 0.0, slot_distance=slot,
            peers=len(self.peers.view()), telemetry_age=None if f.last_rx_wall is None else wall - f.last_rx_wall,
            nacks=self.stats.nacks, telemetry_rejected=sum(f.rejected.values()),
        )

    def _event(self, code: int, text: str) -> None:
        t = self.fusion.time() if self.fusion.ready else time.time()
        (log.warning if code == EventCode.WARNING else log.info)("sysid %s: %s", self.sysid, text)
        if self._event_file is not None:
            try:
                self._event_file.write(json.dumps({"t": round(t, 2), "sysid": self.sysid, "text": text}) + "\n")
                self._event_file.flush()
            except OSError as e:
                log.error("sysid %s: event log stopped: %s", self.sysid, e)
                self._event_file = None
        if self.peers is not None:
            raw = text.encode("utf-8")[:32].decode("utf-8", "ignore")
            self.peers.publish_event(code, raw)

    # ------------------------------------------------------------------ shut-down
    def _shutdown(self) -> None:
        """SIGINT/SIGTERM: leave the aircraft in LOITER, not on a heading hold that flies on forever."""
        tick = self.last_tick
        if tick is None or self.fusion.mode != PlaneMode.GUIDED or self._passive:
            return  # passive: the aircraft is another daemon's, LOITER would take it from it
        self._event(EventCode.WARNING, "daemon stopping: LOITER")
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and self.fusion.mode != PlaneMode.LOITER:
            self._send(set_mode(PlaneMode.LOITER))
            until = time.monotonic() + 0.5
            while time.monotonic() < until and self.fusion.mode != PlaneMode.LOITER:
                msg = self.link.recv(0.05)
                if msg is not None:
                    self._handle(msg, time.monotonic())
        if self.fusion.mode != PlaneMode.LOITER:
            log.error("sysid %s: the autopilot did not confirm LOITER", self.sysid)

    def summary(self) -> dict[str, Any]:
        """What the daemon did, for the flight report (written as daemon-<sysid>.json)."""
        return {
            "sysid": self.sysid,
            "ticks": self.stats.ticks,
            "commands_sent": self.stats.commands,
            "command_acks": self.stats.acks,
            "command_nacks": {str(k): v for k, v in sorted(self.stats.nacks_by_command.items())},
            "telemetry_losses": self.stats.telemetry_losses,
            "latency_ms": self.stats.latency(),
            "phases": self._phases,
            "peers": self.peers.counters() if self.peers is not None else {},
            "rejected": self.peers.rejected() if self.peers is not None else {},
            "telemetry_rejected": dict(self.fusion.rejected), "commands_refused": dict(self.link.refused),
            "clock_jumps": self.fusion.clock_jumps, "clock_rebases": self.fusion.clock_rebases,
            "streams": STREAMS,
        }

    def _close(self) -> None:
        if self.cfg.log_dir is not None and self.core is not None:
            try:
                (self.cfg.log_dir / f"daemon-{self.sysid}.json").write_text(json.dumps(self.summary(), indent=1))
            except OSError as e:  # the log is lost, the clean-up below is not
                log.error("sysid %s: summary not written: %s", self.sysid, e)
        for f in (self._tick_file, self._event_file):
            if f is not None:
                try:
                    f.close()
                except OSError as e:
                    log.error("sysid %s: closing a log: %s", self.sysid, e)
        self._tick_file = self._event_file = self._tick_writer = None
        if self.peers is not None:
            peers, self.peers = self.peers, None
            if not _within(CLOSE_S, peers.close):
                # A hung Zenoh session must not keep an aircraft without a controller and a
                # process that ignores SIGTERM: the caller exits without waiting for it.
                self.hung = True
                log.error("sysid %s: Zenoh did not close within %g s; exiting without it", self.sysid, CLOSE_S)
        self.link.close()
