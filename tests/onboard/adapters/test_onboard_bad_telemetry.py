"""A faulty autopilot, real processes: the stub vehicle sends NaN airspeed, NaN yaw and a SYSTEM_TIME
a day ahead for 4 s; the `vl-onboard` flying it keeps ticking and commanding, sends no non-finite
value, and says what it refused.

Found with a faulty stub: a NaN airspeed or yaw became GUIDED commands with NaN values, and the
day-long jump of the autopilot's clock (believed after 3 s, then undone) left the daemon with its
phase timers, command refreshes, heartbeats and status a day in the future: heartbeats came only
from the 5-s wall-clock fallback, and the status stopped.

Everything is read from the stub (what its MAVLink side received), the daemon's tick log, events
and summary, and the Statuses it published on Zenoh (decoded and authenticated, not judged for
freshness: what the daemon sent, not what a ground station made of it); waits poll conditions,
never sleep blind.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from support import FAILSAFE, PAPER, ROOT, Gcs, vl_onboard, wait_until

from protocol import keyspace
from protocol.ardupilot import MavCmd, PlaneMode
from protocol.keys import write_key_file
from protocol.messages import Status, decode
from protocol.shared.zenoh_session import ZenohSettings, loopback_config_text, open_session
from sitl.faults import FaultPlan
from sitl.mavlink_server import Swarm, SwarmThread, start_in_thread
from sitl.ports import free_ports

pytestmark = pytest.mark.integration

SPEEDUP = 10.0
DAY = 86_400.0


class Flight:
    """One stub vehicle (sysid 1) with a fault plan, one daemon flying it, a ground station's view."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.faults = FaultPlan()
        self.port = free_ports(1)[0]
        self.h: SwarmThread = start_in_thread(Swarm(1, base_port=self.port, speedup=SPEEDUP, faults=self.faults,
                                                    params=FAILSAFE))
        self.v = self.h.swarm.vehicle(1)
        key = tmp / "swarm.key"
        write_key_file(key)
        endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
        conf = tmp / "zenoh.json5"
        conf.write_text(loopback_config_text([endpoint], []))
        self.logs = tmp / "logs"
        self.out = tmp / "daemon.out"
        self.proc = subprocess.Popen(
            vl_onboard(PAPER, self.port, 1, key, conf, self.logs),
            stdout=self.out.open("w"), stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        gcs = tmp / "gcs.json5"
        gcs.write_text(loopback_config_text([], [endpoint]))
        self.session = open_session(ZenohSettings(config_file=str(gcs)))
        self.statuses: list[Status] = []
        self._lock = threading.Lock()
        swarm_key = bytes.fromhex(key.read_text().strip())

        def on_status(sample: object) -> None:
            msg = decode(sample.payload.to_bytes(), swarm_key)  # type: ignore[attr-defined]
            assert isinstance(msg, Status)
            with self._lock:
                self.statuses.append(msg)

        self.sub = self.session.declare_subscriber(keyspace.status_key("paper", 1), on_status)

    @property
    def now(self) -> float:
        return self.h.swarm.now

    def call(self, fn: Callable[[], object]) -> object:
        return self.h.call(fn)

    def status(self) -> Status | None:
        with self._lock:
            return self.statuses[-1] if self.statuses else None

    def received(self, t: str) -> int:
        return int(self.call(lambda: self.v.stats.received_by_type.get(t, 0)))  # type: ignore[arg-type]

    def guided(self) -> int:
        """GUIDED_CHANGE_SPEED and _ALTITUDE received: unchanged, each is sent again every 3 s."""
        cmds = (MavCmd.GUIDED_CHANGE_SPEED, MavCmd.GUIDED_CHANGE_ALTITUDE)
        return int(self.call(lambda: sum(self.v.stats.commands.get(c, 0) for c in cmds)))  # type: ignore[arg-type]

    def non_finite(self) -> dict[str, int]:
        return dict(self.call(lambda: dict(self.v.stats.non_finite)))  # type: ignore[call-overload]

    def events(self) -> list[str]:
        f = self.logs / "events-1.jsonl"
        if not f.exists():
            return []
        return [json.loads(ln)["text"] for ln in f.read_text().splitlines() if ln.endswith("}")]

    def alive(self) -> None:
        if self.proc.poll() is not None:
            pytest.fail(f"vl-onboard exited with {self.proc.returncode}:\n{self.out.read_text()[-3000:]}")

    def wait(self, cond: Callable[[], bool], sim_s: float, what: str) -> None:
        """Wait at most ``sim_s`` simulated seconds (plus a wall margin for a loaded machine)."""
        wait_until(cond, sim_s / SPEEDUP + 5.0, what, check=self.alive)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()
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


@pytest.mark.timeout(180)
def test_nan_airspeed_nan_yaw_and_day_long_clock_jumps(flight: Flight) -> None:
    f = flight
    # Take-off (settle, arm, climb) and the leg to WP0 take about 45 simulated seconds.
    f.wait(lambda: int(f.v.ap.mode) == PlaneMode.GUIDED and "phase 0 -> 1: at WP0" in f.events(), 120,
           "GUIDED in phase 1")
    # Control: the stub's counter sees a NaN command when one is sent (here by a raw client).
    control = {f"COMMAND_LONG {MavCmd.GUIDED_CHANGE_SPEED}": 1}
    raw = Gcs(f.port, heartbeat=False)
    raw.conn.mav.command_long_send(1, 1, MavCmd.GUIDED_CHANGE_SPEED, 0, 0.0, math.nan, 0, 0, 0, 0, 0)
    wait_until(lambda: f.non_finite() == control, 5.0, "the control NaN")
    raw.close()

    t0 = float(f.call(lambda: f.h.swarm.now))  # type: ignore[arg-type]
    rolls_before = f.received("SET_ATTITUDE_TARGET")  # the forced roll, every tick

    def plan() -> None:
        f.faults.bad_value(1, "VFR_HUD", "airspeed", math.nan, at=t0, until=t0 + 5.0)
        f.faults.bad_value(1, "ATTITUDE", "yaw", math.nan, at=t0, until=t0 + 5.0)
        f.faults.clock_jump(1, DAY, at=t0 + 8.0, until=t0 + 12.0)  # a glitch: never believed
        f.faults.clock_jump(1, DAY, at=t0 + 20.0, until=t0 + 28.0)  # believed after 5 s, then undone

    f.call(plan)
    # The clock is re-based back 5 s after the second jump ends, at t0 + 33 s.
    f.wait(lambda: "clock re-based -86400 s" in f.events(), 40.0, "the clock back")
    back = f.now
    assert back <= t0 + 36.0, back - t0
    hb_back, refresh_back, status_back = f.received("HEARTBEAT"), f.guided(), f.status()
    f.wait(lambda: f.now >= back + 20.0, 25.0, "20 s more")
    status = f.status()
    assert status is not None and status_back is not None
    after, span = f.now - back, f.now - t0

    # Not a non-finite value left the daemon: the stub still counts the control's one only.
    assert f.non_finite() == control
    # It went on flying GUIDED: a forced roll every tick (10 Hz of the autopilot's clock) ...
    rolls = f.received("SET_ATTITUDE_TARGET") - rolls_before
    assert rolls >= 0.6 * 10 * span, f"{rolls} rolls in {span:.0f} s"
    assert int(f.v.ap.mode) == PlaneMode.GUIDED
    # ... with heartbeats at 1 Hz of the autopilot's clock after the jump back (not the 5-s wall
    # fallback: 3 in 20 s before the fix), the speed and altitude setpoints refreshed every 3 s
    # (the core's timers were a day ahead), and the status at 1 Hz (it stopped).
    hb = f.received("HEARTBEAT") - hb_back
    assert hb >= 0.8 * after, f"{hb} heartbeats in {after:.0f} s after the jump"
    refreshes = f.guided() - refresh_back
    assert refreshes >= 2 * 0.8 * after / 3.0, f"{refreshes} GUIDED setpoints in {after:.0f} s"
    assert status.seq - status_back.seq >= 0.8 * after, (status_back, status)
    # What the telemetry check refused reaches the operator in the status.
    assert status.rejected_by_reason()["telemetry"] >= 100, status

    f.proc.send_signal(signal.SIGTERM)
    assert f.proc.wait(timeout=20) == 0, f.out.read_text()[-2000:]
    summary = json.loads((f.logs / "daemon-1.json").read_text())
    rejected = summary["telemetry_rejected"]
    # 5 s of VFR_HUD and ATTITUDE at 10 Hz; the SYSTEM_TIMEs of the glitch (4) and of each jump
    # until believed (6 and 6, at 1 Hz: a sample either side of a boundary may fall either way).
    assert 45 <= rejected["airspeed"] <= 55 and 45 <= rejected["yaw"] <= 55, rejected
    assert 14 <= rejected["system_time"] <= 18, rejected
    assert summary["commands_refused"] == {}  # nothing non-finite even reached the link
    assert summary["clock_jumps"] == 3 and summary["clock_rebases"] == 2, summary
    clock_events = [e for e in f.events() if "clock" in e]
    assert clock_events == ["autopilot clock jumped +86400 s", "autopilot clock jumped +86400 s",
                            "clock re-based +86400 s", "autopilot clock jumped -86400 s",
                            "clock re-based -86400 s"], clock_events
    with (f.logs / "ticks-1.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    times = [float(r["t"]) for r in rows]
    steps = [b - a for a, b in itertools.pairwise(times)]
    big = [s for s in steps if abs(s) > 1.0]
    # The tick log is stamped with the autopilot's UNIX time, re-based: the day forward and back
    # once (the glitch never shows), every other step a tick (0.1 s; 0.5 s at most when loaded).
    assert len(big) == 2 and abs(big[0] - DAY) < 1.0 and abs(big[1] + DAY) < 1.0, big
    small = [s for s in steps if abs(s) <= 1.0]
    assert min(small) >= 0.08 and max(small) <= 0.5, (min(small), max(small))
    assert summary["ticks"] == len(rows)
