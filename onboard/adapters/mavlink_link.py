"""The MAVLink adapter: a pymavlink connection to one autopilot, as its companion computer.

Thin on purpose: it connects (retrying until a deadline), receives messages, sends the
core's :class:`~onboard.agent.interface.MavCommand` as COMMAND_LONG or COMMAND_INT, asks for the
telemetry streams, heartbeats, and writes the tlog. What the messages mean is
:mod:`onboard.adapters.telemetry`'s job; what to send is :mod:`onboard.agent.core`'s.
"""

from __future__ import annotations

import logging
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # speak MAVLink 2 (must precede the mavutil import)
from pymavlink import mavutil

from onboard.agent.interface import MavCommand
from protocol.ardupilot import ParamType
from protocol.errors import VlswarmError

log = logging.getLogger("vlswarm.mavlink")

COMP_ONBOARD_COMPUTER = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
COMP_AUTOPILOT = 1

# SET_ATTITUDE_TARGET type_mask: ignore the attitude (128), pitch rate (2), yaw rate (4) and
# throttle (64); ArduPlane then forces the roll alone.
ROLL_ONLY_MASK = 128 | 64 | 4 | 2

# The telemetry the loop needs, with the intervals it needs them at (autopilot seconds).
STREAMS: dict[str, float] = {
    "GLOBAL_POSITION_INT": 0.1,  # the 10 Hz tick
    "VFR_HUD": 0.1,  # airspeed
    "ATTITUDE": 0.1,
    "SYSTEM_TIME": 1.0,  # the autopilot's UNIX time
    "GPS_RAW_INT": 0.5,  # fix type: GPS valid or not
    "EXTENDED_SYS_STATE": 1.0,  # landed state
    "SYS_STATUS": 1.0,
    "HOME_POSITION": 2.0,  # TKOFF_ALT is above home: ArduPlane's GLOBAL_POSITION_INT.alt is 0 until then
}

_URL_FORMS = (
    re.compile(r"^(tcp|tcpin|udp|udpin|udpout|udpbcast):[^:\s]+:\d{1,5}$"),
    re.compile(r"^(serial:)?(/dev/[^\s:,]+|COM\d+)([:,]\d+)?$"),
)


class MavlinkUrlError(VlswarmError, ValueError):
    """A --mavlink URL pymavlink would not understand."""


def check_url(url: str) -> str:
    """The URL in pymavlink's form; MavlinkUrlError naming what is accepted otherwise.

    Accepted: ``tcp:HOST:PORT``, ``tcpin:``, ``udp:``/``udpin:`` (listen), ``udpout:HOST:PORT``,
    ``udpbcast:``, and a serial device ``/dev/ttyUSB0`` or ``serial:/dev/ttyUSB0:57600`` /
    ``/dev/ttyUSB0,57600`` (with a baud rate).
    """
    u = url.strip()
    if not any(f.match(u) for f in _URL_FORMS):
        raise MavlinkUrlError(
            f"--mavlink {url!r}: expected tcp:HOST:PORT, udp:HOST:PORT, udpout:HOST:PORT or a serial "
            "device such as /dev/ttyUSB0,57600"
        )
    m = re.match(r"^(?:serial:)?(/dev/[^\s:,]+|COM\d+)[:,](\d+)$", u)
    if m:
        return f"{m.group(1)},{m.group(2)}"
    if u.startswith("serial:"):
        return u[len("serial:"):]
    if u.startswith(("tcp:", "udpout:", "tcpin:", "udp:", "udpin:", "udpbcast:")):
        port = int(u.rsplit(":", 1)[1])
        if not 0 < port < 65536:
            raise MavlinkUrlError(f"--mavlink {url!r}: port {port} outside 1..65535")
    return u


def _refusal(cmd: MavCommand) -> str | None:
    """Why ``cmd`` must not leave (its command and the first bad parameter), or None."""
    for i, x in enumerate(cmd.params):
        try:
            v = float(x)
        except (TypeError, ValueError):
            return f"MAV_CMD {cmd.command} param {i + 1} not a number"
        if not math.isfinite(v):
            return f"MAV_CMD {cmd.command} param {i + 1} {v}"
        if cmd.is_int and i in (4, 5) and not abs(v) <= 214.7483647:  # int32 degrees * 1e7
            return f"MAV_CMD {cmd.command} param {i + 1} out of range"
    return None


@dataclass(frozen=True)
class LinkConfig:
    url: str
    source_system: int = 255  # the autopilot's MAV_GCS_SYSID: only its heartbeats feed the GCS failsafe
    source_component: int = COMP_ONBOARD_COMPUTER
    tlog: Path | None = None


class MavlinkLink:
    """One pymavlink connection. Not thread-safe: the daemon's loop is its only user."""

    def __init__(self, config: LinkConfig) -> None:
        self.config = config
        self.url = check_url(config.url)
        self.conn: Any | None = None
        self.sent = 0
        self.send_errors = 0
        self.refused: dict[str, int] = {}  # commands never sent, by reason ("MAV_CMD 43000 param 1 nan")

    def connect(self, deadline: float) -> None:
        """Open the connection, retrying a refused TCP connect until ``deadline`` (monotonic)."""
        while True:
            try:
                self.conn = mavutil.mavlink_connection(
                    self.url, source_system=self.config.source_system,
                    source_component=self.config.source_component, autoreconnect=True,
                    # One attempt per call: pymavlink's own retries sleep 1 s each (overshooting the
                    # deadline) and print to stdout; this loop retries until the deadline instead.
                    retries=0,
                )
                break
            except OSError as e:  # not listening yet (the autopilot is booting): try again
                if time.monotonic() >= deadline:
                    raise ConnectionError(f"cannot connect to {self.url}: {e}") from e
                time.sleep(0.2)
        self.conn.mav.robust_parsing = True
        if self.config.tlog is not None:
            self.config.tlog.parent.mkdir(parents=True, exist_ok=True)
            self.conn.setup_logfile(str(self.config.tlog), mode="wb")

    def recv(self, timeout: float) -> Any | None:
        """The next message, or None after ``timeout`` s."""
        assert self.conn is not None
        try:
            return self.conn.recv_match(blocking=True, timeout=timeout)
        except (OSError, ConnectionError):
            time.sleep(min(timeout, 0.1))  # the link dropped; autoreconnect re-opens it
            return None

    def _guard(self, fn: Any, *args: Any) -> bool:
        try:
            fn(*args)
            self.sent += 1
            return True
        except (OSError, ConnectionError):
            self.send_errors += 1
            return False

    def _refuse(self, reason: str) -> bool:
        """Count a message that must not leave; log the first of each reason. Always False."""
        n = self.refused.get(reason, 0)
        self.refused[reason] = n + 1
        if n == 0:
            log.error("not sending %s; counted, further ones not logged", reason)
        return False

    def send_command(self, target: int, cmd: MavCommand) -> bool:
        """Put one core command on the link (COMMAND_INT with its frame, or COMMAND_LONG).

        A command with a parameter that is not a finite number, or whose COMMAND_INT x/y do not
        fit in int32, is refused (False), counted in :attr:`refused` and logged once per reason:
        an autopilot may take a NaN speed or heading literally.
        """
        assert self.conn is not None
        p = cmd.params
        reason = _refusal(cmd)
        if reason is not None:
            return self._refuse(reason)
        if cmd.is_int:
            # COMMAND_INT carries x/y as degrees * 1e7 and z as a float.
            return self._guard(
                self.conn.mav.command_int_send, target, COMP_AUTOPILOT, cmd.frame, cmd.command, 0, 0,
                float(p[0]), float(p[1]), float(p[2]), float(p[3]), round(p[4] * 1e7), round(p[5] * 1e7),
                float(p[6]),
            )
        return self._guard(
            self.conn.mav.command_long_send, target, COMP_AUTOPILOT, cmd.command, 0, *(float(x) for x in p)
        )

    def send_roll(self, target: int, roll: float) -> bool:
        """SET_ATTITUDE_TARGET that forces the roll only (rad, right wing down positive).

        ArduPlane reads the type mask inverted: with the attitude ignored (bit 7) and the roll
        rate bit clear, only the roll of the quaternion is taken; pitch, yaw and throttle stay
        with TECS and the navigation (GCS_MAVLINK_Plane::handle_set_attitude_target).
        """
        assert self.conn is not None
        if not math.isfinite(roll):
            return self._refuse(f"SET_ATTITUDE_TARGET roll {roll}")
        q = [math.cos(roll / 2.0), math.sin(roll / 2.0), 0.0, 0.0]
        return self._guard(
            self.conn.mav.set_attitude_target_send, 0, target, COMP_AUTOPILOT, ROLL_ONLY_MASK, q, 0.0, 0.0, 0.0, 0.0,
        )

    def heartbeat(self) -> bool:
        """Our companion heartbeat (from MAV_GCS_SYSID, so ArduPlane's GCS failsafe counts it)."""
        assert self.conn is not None
        return self._guard(
            self.conn.mav.heartbeat_send, mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavutil.mavlink.MAV_STATE_ACTIVE,
        )

    def set_param(self, target: int, name: str, value: float) -> bool:
        """PARAM_SET (REAL32); the autopilot answers with PARAM_VALUE, which the caller waits for.

        A non-finite value is refused (False, counted in :attr:`refused`), like a command's.
        """
        assert self.conn is not None
        if not math.isfinite(value):
            return self._refuse(f"PARAM_SET {name} {value}")
        return self._guard(
            self.conn.mav.param_set_send, target, COMP_AUTOPILOT, name.encode(), float(value),
            ParamType.REAL32,
        )

    def read_params(self, target: int, names: Sequence[str], deadline: float,
                    on_message: Callable[[Any], object] | None = None, resend_s: float = 1.0,
                    heartbeat_s: float | None = 1.0) -> dict[str, float]:
        """PARAM_REQUEST_READ each of ``names`` (by name) until all are answered or ``deadline``.

        Returns the values answered by ``target`` (PARAM_VALUE carries every type as a float);
        a name missing from the result was not answered: ArduPilot says nothing about a name
        it does not have, so only the deadline ends the wait for one. Unanswered names are asked
        again every ``resend_s`` s (a request or its answer lost on a radio link). Every other
        message goes to ``on_message``; a heartbeat goes out every ``heartbeat_s`` s so that
        the autopilot's GCS failsafe, if it is on, does not fire while we read (None: none).
        """
        assert self.conn is not None
        got: dict[str, float] = {}
        asked = last_hb = -math.inf
        while True:
            now = time.monotonic()
            missing = [n for n in names if n not in got]
            if not missing or now >= deadline:
                return got
            if now - asked >= resend_s:
                asked = now
                for n in missing:
                    self._guard(self.conn.mav.param_request_read_send, target, COMP_AUTOPILOT, n.encode(), -1)
            if heartbeat_s is not None and now - last_hb >= heartbeat_s:
                last_hb = now
                self.heartbeat()
            msg = self.recv(min(0.2, max(deadline - now, 0.0)))
            if msg is None:
                continue
            if msg.get_type() == "PARAM_VALUE" and msg.get_srcSystem() == target:
                pid = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) else msg.param_id
                if pid in names:
                    got[pid] = float(msg.param_value)
            elif on_message is not None:
                on_message(msg)

    def request_streams(self, target: int, streams: dict[str, float] = STREAMS) -> None:
        """SET_MESSAGE_INTERVAL for every stream the loop needs."""
        assert self.conn is not None
        for name, interval in streams.items():
            msgid = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
            self._guard(
                self.conn.mav.command_long_send, target, COMP_AUTOPILOT,
                mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(msgid), interval * 1e6, 0, 0, 0, 0, 0,
            )

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception as e:  # pymavlink's close fails on a socket autoreconnect already dropped
                log.debug("close: %s", e)
            self.conn = None
