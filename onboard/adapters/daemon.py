"""The daemon's loop: telemetry in, the core's decision, GUIDED commands and our state out.

The loop is driven by the autopilot's telemetry, not by a wall-clock timer: each new
GLOBAL_POSITION_INT (asked for at 10 Hz of the autopilot's time) is one tick, so the daemon
runs at the autopilot's pace under the SITL's speedup as in flight. What it does per tick is
:meth:`onboard.agent.core.AgentCore.step`, the same call the lockstep simulator makes.

This module is the IO: MAVLink and Zenoh in and out, the clocks, the files. What to do about
what it hears is decided by :class:`onboard.agent.supervisor.Supervisor`, pure, which the
lockstep simulator runs as well; the daemon hands it the times and facts and carries out its
verdicts.

Failsafes that are the daemon's (the phase manager handles lost peers and N):

* telemetry silent for ``autopilot.telemetry_timeout`` s (wall clock: the autopilot's own
  clock is what stopped) -> no commands and no heartbeats, an event and a warning, until it
  comes back: a companion that cannot hear its aircraft is not flying it, and its silence lets
  the autopilot's GCS failsafe act if the loss lasts (else the last heading hold flies on);
* position invalid (GPS lost, estimator without origin) while we fly GUIDED -> LOITER;
* every peer lost -> the core flies on as a team of one; we report it;
* SIGINT/SIGTERM, or an internal error -> LOITER (RTL with ``safety.on_stop = "rtl"``) if we
  were flying it, confirmed within 3 s, then the exit;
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
from onboard.agent.interface import Action, AttitudeTarget, OwnState
from onboard.agent.phases import Kinematics, PeerState
from onboard.agent.supervisor import Event, Supervisor, SupervisorConfig
from onboard.mission import Mission
from protocol.ardupilot import MavCmd, MavResult
from protocol.errors import VlswarmError
from protocol.flags import Flag
from protocol.keyspace import state_key
from protocol.messages import EventCode
from protocol.shared.zenoh_session import ZenohSettings

log = logging.getLogger("vlswarm.onboard")

TICK_MIN = 0.09  # s of autopilot time: a faster position stream is not a faster loop
CLOSE_S = 1.5  # s (wall) the Zenoh session is given to close
# s (wall) from the stop (signal or failure) to the process's end whatever hangs: the 3 s of
# the stop mode's confirmation (supervisor.STOP_CONFIRM_S), the clean-up, and a margin.
EXIT_BOUND_S = 6.0
TWIN_LISTEN_S = 1.5  # s (wall) listening for a daemon already flying our sysid before taking control
TWIN_COUNT = 3  # its states seen within 5 s: one stray capture is not a twin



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
        self.sup = Supervisor(SupervisorConfig.of(cfg.mission, cfg.heartbeat_s, cfg.status_s), self.sysid)
        self._last_tick_t = -math.inf  # steady: the position stream's pace
        self._tick_file: Any = None
        self._tick_writer: Any = None
        self._event_file: Any = None
        self._param_echo: dict[str, float] | None = None
        self._mode_requested: int | None = None
        self.hung = False  # a clean-up step did not finish in time: the process must not wait on it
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
        self._emit(self.sup.started(sysid, self._preflight.warnings))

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
            self.sup.yield_to_twin()
            # Tell the twin, so that it reports the duplicate to the operator: a few of our own
            # states (their low seqs are refused as replays by everyone else).
            p = self.fusion.position
            for _ in range(TWIN_COUNT + 2):
                peers.publish_state(lat=p.lat if p else 0.0, lon=p.lon if p else 0.0, alt=p.alt if p else 0.0,
                                    vn=0.0, ve=0.0, vd=0.0, phase=0, epoch=0, flags=int(Flag.HOLD),
                                    time_s=self.fusion.time() if self.fusion.unix_minus_boot is not None else None)
                # Spaced, and the session kept open a moment: Zenoh batches puts, and closing
                # at once could drop them.
                gap = time.monotonic() + 0.1
                self._wait(lambda g=gap: time.monotonic() >= g, gap + 5.0, "telling the twin")
            raise DaemonError(
                f"sysid {self.sysid} is already flown by another vl-onboard (its states are on "
                f"{state_key(self.mission.team.name, self.sysid)}): not taking control")

    def _check_twin(self, wall: float) -> None:
        """In flight, once a second: another daemon publishing our sysid (the supervisor says
        which of the two stops)."""
        if self.peers is None or not self.sup.twin_due(wall):
            return
        seqs = self.peers.twin_seqs(count=TWIN_COUNT)
        if seqs is None:
            return
        v = self.sup.twin(*seqs, commanding=not self.peers.twin_holds())
        self._emit(v.events)
        if v.stop:
            self.stop.set()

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
            if self.sup.starting(time.monotonic(), self.fusion.sysid if self.fusion.mode is not None else None):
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
            # Whatever broke, the aircraft is not left on our last setpoints: the stop mode
            # first (the forced roll would lapse in 3 s anyway), then the error to the operator.
            mode = self.sup.cfg.stop_mode.name
            log.exception("sysid %s: the daemon failed; handing the aircraft to %s", self.sysid, mode)
            try:
                self._shutdown()
            except Exception as e:  # the link itself may be what failed
                log.error("sysid %s: %s could not be sent: %s", self.sysid, mode, e)
            raise
        finally:
            try:
                self._close()
            except Exception as e:  # a full disk in the summary must not hide the first error
                log.error("sysid %s: closing: %s", self.sysid, e)
        if self.sup.passive:
            raise DaemonError(f"sysid {self.sysid}: another vl-onboard, started earlier, flies this aircraft: "
                              "stopped commanding it")
        if self.sup.twin_tie:
            raise DaemonError(f"sysid {self.sysid}: another vl-onboard started at the same time on this aircraft: "
                              "both stopped; start one")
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
            if step is not None:
                # The peers' clock follows the autopilot's re-based one; the loop is paced by
                # steady_time, which the step does not move.
                self.clock.reset()
            self._emit(self.sup.clock(jump, step))
            self.clock.observe(wall, self.fusion.time())
            return self.fusion.steady_time() - self._last_tick_t >= TICK_MIN
        return False

    def _tick(self, wall: float) -> bool:
        assert self.core is not None and self.peers is not None
        own = self.fusion.own_state()
        now = own.t  # the autopilot's UNIX time: the peers' ages, our states' stamps, the logs
        steady = self.fusion.steady_time()  # never jumps: the core's timers and our schedules
        begin = self.sup.begin_tick(self.peers.take_commands())
        self._emit(begin.events)
        peers = self._peer_states(now)
        tick = self.core.step(steady, own, peers, begin.order)
        info = self.peers.epoch_info()
        v = self.sup.end_tick(wall, steady, own, tick, info.epoch, info.command)
        for a in v.actions:
            self._send(a)
        self._last_tick_t = steady
        self.stats.ticks += 1
        d = tick.decision
        p = self.fusion.position
        assert p is not None
        if v.publish_state:
            # The velocity the laws flew (autopilot.velocity_filter_s), so that peers see the same.
            ve, vn, vd = (tick.vel[0], tick.vel[1], -tick.vel[2]) if tick.vel is not None else (p.ve, p.vn, p.vd)
            self.peers.publish_state(lat=p.lat, lon=p.lon, alt=p.alt, vn=vn, ve=ve, vd=vd, phase=int(d.phase),
                                     epoch=d.epoch, command=int(v.command), flags=int(d.flags), time_s=now,
                                     team=d.team_mask or 0, heard=d.heard_mask or 0)
        self._emit(v.events)
        if self._tick_writer is not None:
            try:
                self._tick_writer.writerow(tick_row(now, self.sysid, own, tick))
            except OSError as e:  # a full disk degrades the log, never the flight
                log.error("sysid %s: tick log stopped: %s", self.sysid, e)
                self._tick_writer = None
        if v.heartbeat:
            self.link.heartbeat()
        if v.status:
            self._publish_status(wall)
        return True

    @property
    def last_tick(self) -> Tick | None:
        """The core's last tick (the supervisor keeps it: its health bits and its stop read it)."""
        return self.sup.last

    @property
    def last_own(self) -> OwnState | None:
        return self.sup.last_own

    def _housekeeping(self, wall: float) -> None:
        """What must happen even when telemetry stops: the telemetry failsafe, status to the operator."""
        self._check_twin(wall)
        v = self.sup.idle(wall, self.fusion.last_rx_wall)
        self._emit(v.events)
        if v.heartbeat:
            self.link.heartbeat()
        if v.status:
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
        health = self.sup.health(bool(f.armed), f.last_rx_wall is not None, f.position_valid())
        self.peers.publish_status(
            mode=f.mode, health=int(health), airspeed=f.airspeed or 0.0, slot_distance=self.sup.slot_distance(),
            peers=len(self.peers.view()), telemetry_age=None if f.last_rx_wall is None else wall - f.last_rx_wall,
            nacks=self.stats.nacks, telemetry_rejected=sum(f.rejected.values()),
        )

    def _emit(self, events: tuple[Event, ...]) -> None:
        for e in events:
            self._event(e.code, e.text)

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
        """SIGINT/SIGTERM or a failure: the supervisor's stop mode (LOITER, or RTL by
        ``safety.on_stop``), asked for until the autopilot confirms it or 3 s have passed."""
        s = self.sup.begin_stop(time.monotonic(), self.fusion.mode)
        while True:
            self._emit(s.events)
            for a in s.actions:
                self._send(a)
            if s.done:
                break
            msg = self.link.recv(0.05)
            if msg is not None:
                self._handle(msg, time.monotonic())
            s = self.sup.stopping(time.monotonic(), self.fusion.mode)
        if s.confirmed is False and s.mode is not None:
            log.error("sysid %s: the autopilot did not confirm %s", self.sysid, s.mode.name)

    def summary(self) -> dict[str, Any]:
        """What the daemon did, for the flight report (written as daemon-<sysid>.json)."""
        return {
            "sysid": self.sysid,
            "ticks": self.stats.ticks,
            "commands_sent": self.stats.commands,
            "command_acks": self.stats.acks,
            "command_nacks": {str(k): v for k, v in sorted(self.stats.nacks_by_command.items())},
            "telemetry_losses": self.sup.telemetry_losses,
            "latency_ms": self.stats.latency(),
            "phases": self.sup.phases,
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
