"""Helpers shared by the test modules (on the path through pytest's `pythonpath = tests`).

The test modules import these from here, never from one another; tests/conftest.py holds the
fixtures built on them.
"""

from __future__ import annotations

import os
import random
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

os.environ.setdefault("MAVLINK20", "1")  # pymavlink sends MAVLink 2 (must precede mavutil)

import pytest
import zenoh
from pymavlink import mavutil

from protocol.ardupilot import MavCmd, PlaneMode
from sitl.arduplane import failsafe_params

T = TypeVar("T")

ROOT = Path(__file__).resolve().parents[1]  # the repository
PAPER = ROOT / "examples" / "paper.toml"  # the paper's mission (Table I, Section IV-B)


def vl_onboard(mission: Path, port: int, sysid: int, key_file: Path, zenoh_conf: Path, log_dir: Path,
               *extra: str) -> list[str]:
    """The command line of one vl-onboard flying the stub vehicle on ``port``."""
    return [sys.executable, "-m", "onboard.adapters.cli", "--mission", str(mission),
            "--mavlink", f"tcp:127.0.0.1:{port}", "--sysid", str(sysid), "--key-file", str(key_file),
            "--zenoh-config", str(zenoh_conf), "--log-dir", str(log_dir), *extra]


def wait_until(cond: Callable[[], T], timeout: float, what: str = "condition",
               check: Callable[[], Any] = lambda: None, poll: float = 0.01) -> T:
    """Poll ``cond`` until it returns a truthy value, which is returned; fail the test naming
    ``what`` after ``timeout`` s of wall time. ``check`` runs on every poll (e.g. fail at once if a
    process died)."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        check()
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


@dataclass
class FakePayload:
    """A Zenoh payload as the subscriber callbacks read it."""

    data: bytes

    def to_bytes(self) -> bytes:
        return self.data

    def __len__(self) -> int:  # ZBytes has it: receivers check the length before copying
        return len(self.data)


class FakeSample:
    """A Zenoh sample as the subscriber callbacks read it: key, payload, kind."""

    def __init__(self, key_expr: str, payload: FakePayload | None, kind: object = None) -> None:
        self.key_expr = key_expr
        self.payload = payload
        self.kind = zenoh.SampleKind.PUT if kind is None else kind


SPEEDUP = 10.0  # simulated seconds per wall second in the integration tests
# The GCS failsafe as an operator sets it on every aircraft vl-onboard flies (it refuses to fly
# without), FS_LONG_TIMEOUT at 20 s for the 10x (sitl.arduplane.failsafe_params): every stub a
# daemon flies in these tests is given it, unless the test is about its absence.
FAILSAFE: dict[str, float] = failsafe_params(SPEEDUP)


def free_base_port(n: int) -> int:
    """A base port such that base + 10*i is free for every i < n."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - 10 * n, 10)
        socks = []
        try:
            for i in range(n):
                s = socket.socket()
                s.bind(("127.0.0.1", base + 10 * i))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


class Gcs:
    """A real pymavlink client (TCP) of one stub vehicle, with a reader thread that keeps
    the latest message of each type so tests can poll conditions."""

    def __init__(self, port: int, sysid: int = 255, heartbeat: bool = True) -> None:
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=sysid,
                                               source_component=190, dialect="ardupilotmega",
                                               autoreconnect=False)
        self.latest: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.acks: list[object] = []
        self.received: list[object] = []
        self.keep = False  # keep every message in self.received
        self.lock = threading.Lock()
        self.heartbeat = heartbeat
        self._stop = threading.Event()
        self.target = 0
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._hb = threading.Thread(target=self._beat, daemon=True)
        self._hb.start()
        hb = self.wait_msg("HEARTBEAT", timeout=10)
        self.target = hb.get_srcSystem()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                return
            if m is None:
                continue
            t = m.get_type()
            with self.lock:
                self.latest[t] = m
                self.counts[t] = self.counts.get(t, 0) + 1
                if t == "COMMAND_ACK":
                    self.acks.append(m)
                if self.keep:
                    self.received.append(m)

    def _beat(self) -> None:
        # 1 Hz of *simulated* time, like a GCS running on the swarm's clock.
        while not self._stop.wait(1.0 / SPEEDUP):
            if self.heartbeat:
                try:
                    self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                                 mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                except OSError:
                    return

    def close(self) -> None:
        self._stop.set()
        self._reader.join(2)
        self._hb.join(2)
        self.conn.close()

    def msg(self, t: str):
        with self.lock:
            return self.latest.get(t)

    def wait_msg(self, t: str, cond: Callable[[object], bool] = lambda m: True,
                 timeout: float = 10.0):
        def ok():
            m = self.msg(t)
            return m if m is not None and cond(m) else None
        return wait_until(ok, timeout, f"{t} matching condition")

    def command(self, command: int, *params: float, timeout: float = 5.0) -> int:
        """COMMAND_LONG; returns the MAV_RESULT of its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        with self.lock:
            n = len(self.acks)
        self.conn.mav.command_long_send(self.target, 1, command, 0, *p)
        return self._ack(command, n, timeout)

    def command_int(self, command: int, frame: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0,
                    x: int = 0, y: int = 0, z: float = 0.0, timeout: float = 5.0) -> int:
        """COMMAND_INT; returns the MAV_RESULT of its COMMAND_ACK."""
        with self.lock:
            n = len(self.acks)
        self.conn.mav.command_int_send(self.target, 1, frame, command, 0, 0,
                                       p1, p2, p3, p4, x, y, z)
        return self._ack(command, n, timeout)

    def _ack(self, command: int, n: int, timeout: float) -> int:
        def got():
            with self.lock:
                for a in self.acks[n:]:
                    if a.command == command:
                        return a
            return None
        return wait_until(got, timeout, f"COMMAND_ACK of {command}").result

    def set_mode(self, mode: int) -> int:
        return self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, mode)

    def gpi(self):
        return self.msg("GLOBAL_POSITION_INT")

    def rate(self, msgid: int, hz: float) -> int:
        return self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / hz)


def fly_to_altitude(gcs: Gcs, tkoff_alt: float = 30.0) -> None:
    """Wait for a position, take off in TAKEOFF mode and wait until at TKOFF_ALT."""
    gcs.wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat) > 1e7, timeout=10)
    gcs.conn.mav.param_set_send(gcs.target, 1, b"TKOFF_ALT", tkoff_alt,
                                mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    gcs.wait_msg("PARAM_VALUE", lambda m: m.param_id == "TKOFF_ALT")
    gcs.rate(mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    gcs.rate(mavutil.mavlink.MAVLINK_MSG_ID_VFR_HUD, 10)
    assert gcs.set_mode(PlaneMode.TAKEOFF) == 0
    wait_until(lambda: gcs.command(MavCmd.COMPONENT_ARM_DISARM, 1) == 0, 10, "arming")
    gcs.wait_msg("GLOBAL_POSITION_INT", lambda m: m.relative_alt > (tkoff_alt - 2) * 1000,
                 timeout=60 / SPEEDUP * 10)
