"""Fault injection for the stub vehicles: packet loss, link cut, vehicle lost, GPS glitch, GPS loss,
a bad value in a telemetry field, a jump of the autopilot's clock.

A :class:`FaultPlan` is pure data plus a seeded random generator; the server consults it
for every MAVLink packet (:meth:`FaultPlan.drop`) and applies scheduled events at the
right simulated time (:meth:`FaultPlan.due`). Times are simulated seconds on the swarm
clock. The same plan can be filled from the command line (:func:`parse_loss`,
:func:`parse_at`, :func:`parse_glitch`, :func:`parse_gps_loss`) or from a test through its
methods.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from enum import StrEnum


@dataclass
class GpsGlitch:
    """Shift the reported position of ``sysid`` by (north, east) metres from ``start`` for
    ``duration`` seconds (the truth is unchanged, so the estimate jumps)."""

    sysid: int
    start: float
    north: float
    east: float
    duration: float = math.inf
    active: bool = False


@dataclass
class GpsLoss:
    """``sysid``'s GPS loses its fix from ``start`` for ``duration`` seconds: GPS_RAW_INT reports
    fix type 1 (no fix), no satellites and lat/lon 0. The estimator keeps its origin and
    dead-reckons, as ArduPlane's EKF does for a while on airspeed, so GLOBAL_POSITION_INT goes on and modes
    that need a position (LOITER, RTL) are still accepted: telling "no fix" from "a position" is
    the companion's job."""

    sysid: int
    start: float
    duration: float = math.inf


@dataclass
class BadValue:
    """From ``start`` for ``duration`` s, every ``message`` (a MAVLink type name) ``sysid`` sends
    carries ``value`` in ``field``: a faulty autopilot's NaN airspeed or INT32_MAX latitude. The
    truth and the other fields are unchanged."""

    sysid: int
    message: str
    field: str
    value: float
    start: float
    duration: float = math.inf


@dataclass
class ClockJump:
    """From ``start`` for ``duration`` s, ``sysid``'s SYSTEM_TIME (its UNIX time, not
    ``time_boot_ms``) is ``step`` s off: a GPS time glitch or a wrong RTC set."""

    sysid: int
    start: float
    step: float
    duration: float = math.inf


@dataclass
class FaultPlan:
    """Faults per system id. ``loss`` is the probability (0..1) of dropping each MAVLink
    packet in either direction; ``cut_at`` is when a vehicle's link goes silent (TCP stays
    open, no byte flows either way, as a radio out of range); ``restore_at`` ends a cut;
    ``kill_at`` is when a vehicle is lost (stops flying and serving, as if crashed)."""

    loss: dict[int, float] = field(default_factory=dict)
    cut_at: dict[int, float] = field(default_factory=dict)
    restore_at: dict[int, float] = field(default_factory=dict)
    kill_at: dict[int, float] = field(default_factory=dict)
    glitches: list[GpsGlitch] = field(default_factory=list)
    gps_losses: list[GpsLoss] = field(default_factory=list)
    bad_values: list[BadValue] = field(default_factory=list)
    clock_jumps: list[ClockJump] = field(default_factory=list)
    seed: int = 0
    dropped: dict[int, int] = field(default_factory=dict)  # packets dropped, per sysid

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)

    # ---------------------------------------------------------------- test API
    def set_loss(self, sysid: int, p: float) -> None:
        """Drop each packet of ``sysid``'s link with probability ``p``."""
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"loss probability must be in [0, 1], got {p}")
        self.loss[sysid] = p

    def cut_link(self, sysid: int, at: float = 0.0, until: float | None = None) -> None:
        """Silence ``sysid``'s link from simulated time ``at`` (until ``until``)."""
        self.cut_at[sysid] = at
        if until is not None:
            self.restore_at[sysid] = until

    def restore_link(self, sysid: int) -> None:
        """End any cut of ``sysid``'s link now."""
        self.cut_at.pop(sysid, None)
        self.restore_at.pop(sysid, None)

    def kill(self, sysid: int, at: float = 0.0) -> None:
        """Lose vehicle ``sysid`` at simulated time ``at``."""
        self.kill_at[sysid] = at

    def gps_glitch(self, sysid: int, start: float, north: float, east: float,
                   duration: float = math.inf) -> None:
        """Schedule a GPS glitch (see :class:`GpsGlitch`)."""
        self.glitches.append(GpsGlitch(sysid, start, north, east, duration))

    def gps_loss(self, sysid: int, at: float = 0.0, until: float | None = None) -> None:
        """Lose ``sysid``'s GPS fix from simulated time ``at`` (until ``until``); see :class:`GpsLoss`."""
        if until is not None and until <= at:
            raise ValueError(f"GPS loss must end after it starts, got {at}..{until}")
        self.gps_losses.append(GpsLoss(sysid, at, math.inf if until is None else until - at))

    def bad_value(self, sysid: int, message: str, fld: str, value: float, at: float = 0.0,
                  until: float | None = None) -> None:
        """``sysid`` sends ``value`` in ``message.fld`` from ``at`` (until ``until``); see :class:`BadValue`."""
        if until is not None and until <= at:
            raise ValueError(f"a bad value must end after it starts, got {at}..{until}")
        self.bad_values.append(BadValue(sysid, message, fld, value, at, math.inf if until is None else until - at))

    def clock_jump(self, sysid: int, step: float, at: float = 0.0, until: float | None = None) -> None:
        """``sysid``'s SYSTEM_TIME ``step`` s off from ``at`` (until ``until``); see :class:`ClockJump`."""
        if not math.isfinite(step) or (until is not None and until <= at):
            raise ValueError(f"expected a finite step and an end after the start, got {step} at {at}..{until}")
        self.clock_jumps.append(ClockJump(sysid, at, step, math.inf if until is None else until - at))

    # ---------------------------------------------------------------- queries
    def link_up(self, sysid: int, now: float) -> bool:
        """False while ``sysid``'s link is cut."""
        t = self.cut_at.get(sysid)
        if t is None or now < t:
            return True
        r = self.restore_at.get(sysid)
        return r is not None and now >= r

    def drop(self, sysid: int, now: float) -> bool:
        """Whether one packet on ``sysid``'s link is lost (cut link or random loss)."""
        lost = not self.link_up(sysid, now)
        if not lost:
            p = self.loss.get(sysid, 0.0)
            lost = p > 0.0 and self._rng.random() < p
        if lost:
            self.dropped[sysid] = self.dropped.get(sysid, 0) + 1
        return lost

    def killed(self, sysid: int, now: float) -> bool:
        """True once ``sysid`` is lost."""
        t = self.kill_at.get(sysid)
        return t is not None and now >= t

    def gps_offset(self, sysid: int, now: float) -> tuple[float, float]:
        """Sum of the active GPS glitches of ``sysid`` at ``now`` (north, east metres)."""
        n = e = 0.0
        for g in self.glitches:
            if g.sysid == sysid and g.start <= now < g.start + g.duration:
                n += g.north
                e += g.east
        return (n, e)

    def gps_lost(self, sysid: int, now: float) -> bool:
        """True while a :class:`GpsLoss` of ``sysid`` is active."""
        return any(g.sysid == sysid and g.start <= now < g.start + g.duration for g in self.gps_losses)


    def bad_fields(self, sysid: int, message: str, now: float) -> list[tuple[str, float]]:
        """The (field, value) pairs to put into ``sysid``'s ``message`` at ``now``."""
        return [(b.field, b.value) for b in self.bad_values
                if b.sysid == sysid and b.message == message and b.start <= now < b.start + b.duration]

    def clock_step(self, sysid: int, now: float) -> float:
        """Sum of the active clock jumps of ``sysid`` at ``now``, s."""
        return sum(j.step for j in self.clock_jumps if j.sysid == sysid and j.start <= now < j.start + j.duration)


def parse_loss(text: str) -> tuple[int, float]:
    """``SYSID:P`` -> (sysid, probability)."""
    sid, _, p = text.partition(":")
    sysid, prob = int(sid), float(p)
    if not 1 <= sysid <= 255 or not 0.0 <= prob <= 1.0:
        raise ValueError(f"expected SYSID:P with 1<=SYSID<=255 and 0<=P<=1, got {text!r}")
    return sysid, prob


def parse_at(text: str) -> tuple[int, float]:
    """``SYSID@T`` -> (sysid, simulated seconds)."""
    sid, sep, t = text.partition("@")
    if not sep:
        raise ValueError(f"expected SYSID@T, got {text!r}")
    sysid, at = int(sid), float(t)
    if not 1 <= sysid <= 255 or not (math.isfinite(at) and at >= 0.0):
        raise ValueError(f"expected SYSID@T with 1<=SYSID<=255 and T>=0, got {text!r}")
    return sysid, at


def parse_glitch(text: str) -> GpsGlitch:
    """``SYSID@T:NORTH,EAST[:DURATION]`` (metres, seconds) -> :class:`GpsGlitch`."""
    head, sep, rest = text.partition(":")
    if not sep:
        raise ValueError(f"expected SYSID@T:NORTH,EAST[:DURATION], got {text!r}")
    sysid, at = parse_at(head)
    parts = rest.split(":")
    n, e = (float(x) for x in parts[0].split(","))
    dur = float(parts[1]) if len(parts) > 1 else math.inf
    if not (math.isfinite(n) and math.isfinite(e)) or dur <= 0.0:
        raise ValueError(f"bad glitch {text!r}")
    return GpsGlitch(sysid, at, n, e, dur)


def parse_gps_loss(text: str) -> GpsLoss:
    """``SYSID@T[:DURATION]`` (seconds) -> :class:`GpsLoss`."""
    head, sep, dur_text = text.partition(":")
    sysid, at = parse_at(head)
    dur = float(dur_text) if sep else math.inf
    if not dur > 0.0:
        raise ValueError(f"expected SYSID@T[:DURATION] with DURATION > 0, got {text!r}")
    return GpsLoss(sysid, at, dur)


class DaemonFaultKind(StrEnum):
    """A fault of the companion's side, for the lockstep simulator (sitl/sim.py), where the
    daemon's supervisor (onboard/agent/supervisor.py) meets it as the daemon would."""

    TELEMETRY_LOSS = "telemetry_loss"  # the autopilot link cut both ways for ``duration``
    GPS_LOSS = "gps_loss"  # no fix for ``duration``: the position invalid, the estimator on
    CRASH = "crash"  # an unhandled exception: the stop mode (safety.on_stop) asked, then silence
    KILL = "kill"  # SIGKILL: silence at once, no heartbeat more
    CLOCK_JUMP = "clock_jump"  # SYSTEM_TIME ``step`` s off for ``duration``
    ABORT_RTL = "abort_rtl"  # the operator's `vl-gcs abort --rtl` (sysid 0: the whole team)


@dataclass(frozen=True, slots=True)
class DaemonFault:
    """One daemon-side fault of a lockstep flight (:attr:`sitl.sim.SimConfig.faults`).

    It starts ``at`` s of simulated time, or with ``phase`` set, ``at`` s after the agent
    (sysid 0: every flying agent) first entered that phase, which a test can name without
    knowing when the flight gets there."""

    kind: DaemonFaultKind
    sysid: int = 0
    at: float = 0.0
    phase: int | None = None
    duration: float = math.inf  # TELEMETRY_LOSS, GPS_LOSS, CLOCK_JUMP
    step: float = 0.0  # CLOCK_JUMP, s

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at) and self.at >= 0.0) or not self.duration > 0.0:
            raise ValueError(f"{self.kind}: expected at >= 0 and a duration > 0, got {self.at}, {self.duration}")
        if self.sysid == 0 and self.kind != DaemonFaultKind.ABORT_RTL:
            raise ValueError(f"{self.kind}: names one agent (sysid 0, the whole team, is for abort_rtl only)")
        if self.kind == DaemonFaultKind.CLOCK_JUMP and not (math.isfinite(self.step) and self.step != 0.0):
            raise ValueError(f"clock_jump: expected a finite nonzero step, got {self.step}")
