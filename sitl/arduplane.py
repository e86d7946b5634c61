"""Real ArduPlane SITL instances for the demo and the tests: launch them, isolate them, record
their truth.

ArduPlane SITL (``arduplane``, ArduPilot's own firmware built for the host) listens on every
interface, so it and all its clients run inside a loopback-only network namespace
(:func:`ensure_isolated` re-executes the calling command inside ``unshare -rn`` when needed).
Instance i serves MAVLink on TCP 5760+10·i (SERIAL0, the daemon's), 5762+10·i (SERIAL1,
the truth recorder's) and 5763+10·i, with system id i+1.

Each instance runs its own simulated clock: at a speedup on a busy machine they drift apart
by seconds. The truth is therefore sampled at the recorder's wall clock (what is physically
simultaneous for daemons talking over the network), each vehicle's last position carried
along its velocity to the sampling instant; ``t`` is in simulated seconds since launch.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from onboard.adapters.telemetry import NO_ORIGIN_DEG
from onboard.agent.preflight import MAX_FS_TIMEOUT_S
from protocol.ardupilot import GCS_FAILSAFE_PARAMS
from protocol.errors import VlswarmError
from sitl.truth import TruthRecorder

NO_ORIGIN_E7 = NO_ORIGIN_DEG * 1e7  # GLOBAL_POSITION_INT's lat/lon units

SERIAL0_BASE = 5760  # instance i: SERIAL0 on 5760 + 10·i
SERIAL1_BASE = 5762
PORT_STEP = 10
PR_SET_PDEATHSIG = 1
ENV_BINARY = "VLSWARM_ARDUPLANE"  # the binary the ArduPlane test tier and `make` look for


class ArduPlaneError(VlswarmError):
    """ArduPlane SITL cannot be run here (no binary, no namespace, an instance died)."""


def isolated() -> bool:
    """True inside a network namespace whose only interface is loopback."""
    # Not /sys/class/net: sysfs shows the namespace it was mounted in, not this process's.
    try:
        return {name for _, name in socket.if_nameindex()} <= {"lo"}
    except OSError:
        return False


def ensure_isolated(argv: Sequence[str]) -> None:
    """Re-execute ``argv`` inside a new loopback-only network namespace unless already in one.

    ArduPlane SITL listens on all interfaces; inside ``unshare -rn`` nothing outside this
    machine's new loopback can reach it, and several runs on one machine cannot collide on
    its fixed ports.
    """
    if isolated():
        return
    if os.environ.get("VLSWARM_NETNS") == "1":
        raise ArduPlaneError("could not enter a loopback-only network namespace")
    unshare, ip = shutil.which("unshare"), shutil.which("ip")
    if unshare is None or ip is None:
        raise ArduPlaneError("ArduPlane SITL needs `unshare` (util-linux) and `ip` (iproute2) for a loopback-only "
                             "network namespace")
    script = 'ip link set lo up && exec "$@"'
    os.environ["VLSWARM_NETNS"] = "1"  # no second re-execution if the namespace does not take
    os.execv(unshare, [unshare, "-rn", "sh", "-c", script, "sh", *argv])


def find_binary(path: str | os.PathLike[str] | None) -> Path:
    """The ArduPlane SITL binary at ``path``: a file, or a folder holding ``arduplane``."""
    if path is None:
        raise ArduPlaneError(f"no ArduPlane SITL binary given (--arduplane PATH or ${ENV_BINARY})")
    p = Path(path)
    if p.is_dir():
        p = p / "arduplane"
    if not p.is_file() or not os.access(p, os.X_OK):
        raise ArduPlaneError(f"{path}: not an executable ArduPlane SITL binary")
    return p.resolve()


def default_parm(binary: Path) -> Path | None:
    """ArduPilot's own default parameters for the plane model, shipped beside the binary."""
    p = binary.parent / "plane.parm"
    return p if p.is_file() else None


def failsafe_params(speedup: float = 1.0) -> dict[str, float]:
    """The GCS failsafe vl-onboard requires (FS_GCS_ENABL 1, FS_LONG_ACTN 1, FS_LONG_TIMEOUT 5),
    for a simulator at ``speedup``.

    FS_LONG_TIMEOUT is in the autopilot's seconds, but what stalls a heartbeat (a busy
    machine, a process scheduled out) is in wall seconds: 5 s at 10x is 0.5 s of wall, and
    with the daemon alive the stub at 10x saw heartbeat gaps of 8.7 and 15.8 simulated seconds
    on this 2-core machine at load 12, each an RTL. So the timeout keeps 5 s of wall time, up
    to the 20 s vl-onboard accepts."""
    return {**GCS_FAILSAFE_PARAMS,
            "FS_LONG_TIMEOUT": min(GCS_FAILSAFE_PARAMS["FS_LONG_TIMEOUT"] * max(speedup, 1.0), MAX_FS_TIMEOUT_S)}


def failsafe_parm(directory: Path, speedup: float = 1.0) -> Path:
    """:func:`failsafe_params` as a parameter file, to load after plane.parm: what an operator
    sets on every aircraft."""
    directory.mkdir(parents=True, exist_ok=True)
    p = directory / "failsafe.parm"
    p.write_text("".join(f"{k} {v:g}\n" for k, v in failsafe_params(speedup).items()))
    return p


@dataclass(frozen=True)
class FleetConfig:
    binary: Path
    homes: tuple[tuple[float, float, float], ...]  # (lat, lon, alt AMSL) of each instance
    workdir: Path
    heading_deg: float = 0.0
    speedup: float = 1.0
    start_time: int = 0  # UNIX time every instance's clock starts at (0: now)
    defaults: tuple[Path, ...] = ()  # parameter files (ArduPilot's plane.parm first)


@dataclass
class Fleet:
    """N ArduPlane SITL processes; a context manager that always stops them."""

    cfg: FleetConfig
    procs: list[subprocess.Popen] = field(default_factory=list)
    start_time: int = 0
    launched_wall: float = 0.0

    def __enter__(self) -> Fleet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, timeout: float = 30.0) -> None:
        c = self.cfg
        self.start_time = c.start_time or int(time.time())
        defaults = ",".join(str(p) for p in c.defaults)
        self.launched_wall = time.monotonic()
        for i, (lat, lon, alt) in enumerate(c.homes):
            d = c.workdir / f"arduplane-{i + 1}"
            d.mkdir(parents=True, exist_ok=True)
            argv = [str(c.binary), "-I", str(i), "--model", "plane", "--speedup", f"{c.speedup:g}",
                    "--sysid", str(i + 1), "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{c.heading_deg:g}", "-w",
                    "--serial0", "tcp:0", "--start-time", str(self.start_time)]
            if defaults:
                argv += ["--defaults", defaults]
            log = (d / "arduplane.log").open("w")
            self.procs.append(subprocess.Popen(argv, cwd=d, stdout=log, stderr=subprocess.STDOUT,
                                               stdin=subprocess.DEVNULL, preexec_fn=die_with_parent))
        deadline = time.monotonic() + timeout
        for i in range(len(c.homes)):
            _wait_port(SERIAL0_BASE + PORT_STEP * i, deadline, self.check)

    def check(self) -> None:
        """Raise if an instance died."""
        for i, p in enumerate(self.procs):
            if p.poll() is not None:
                log = self.cfg.workdir / f"arduplane-{i + 1}" / "arduplane.log"
                tail = log.read_text(errors="replace")[-800:] if log.is_file() else ""
                raise ArduPlaneError(f"ArduPlane instance {i + 1} exited with status {p.returncode}: {tail}")

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def sim_time(self, wall: float | None = None) -> float:
        """Simulated seconds since launch, as the speedup counts them (the truth's ``t``)."""
        wall = time.monotonic() if wall is None else wall
        return (wall - self.launched_wall) * self.cfg.speedup


def die_with_parent() -> None:
    """A child gets SIGTERM if its parent dies, even by SIGKILL: no orphan keeps a port or flies on."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _wait_port(port: int, deadline: float, check: Callable[[], None]) -> None:
    while True:
        check()
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if time.monotonic() > deadline:
            raise ArduPlaneError(f"ArduPlane SITL did not listen on TCP {port}")
        time.sleep(0.1)


class TruthTap:
    """ArduPlane's own GLOBAL_POSITION_INT of every instance, read on SERIAL1, resampled at 10 Hz.

    A thread per run: connects to 5762+10·i, asks for the position at 10 Hz, and every 0.1 s of
    simulated time records each vehicle's last position carried along its velocity to now.
    """

    def __init__(self, n: int, fleet: Fleet, recorder: TruthRecorder) -> None:
        self.n = n
        self.fleet = fleet
        self.recorder = recorder
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth-tap", daemon=True)
        self._last: dict[int, tuple[float, float, float, float, float, float, float]] = {}
        self.samples = 0

    def start(self) -> TruthTap:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def __enter__(self) -> TruthTap:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        conns = {}
        for i in range(self.n):
            url = f"tcp:127.0.0.1:{SERIAL1_BASE + PORT_STEP * i}"
            conns[i + 1] = mavutil.mavlink_connection(url, source_system=254, autoreconnect=True)
        asked = -math.inf
        next_sample = self.fleet.sim_time()
        while not self._stop.is_set():
            now = time.monotonic()
            if now - asked > 5.0:  # until every stream flows, and again if an instance lost it
                asked = now
                for sysid, c in conns.items():
                    with contextlib.suppress(OSError):
                        c.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5,
                                                0, 0, 0, 0, 0)
            for sysid, c in conns.items():
                while True:
                    try:
                        m = c.recv_match(type="GLOBAL_POSITION_INT", blocking=False)
                    except (OSError, ConnectionError):
                        m = None
                    if m is None:
                        break
                    if m.get_srcSystem() != sysid or (abs(m.lat) < NO_ORIGIN_E7 and abs(m.lon) < NO_ORIGIN_E7):
                        continue  # no EKF origin yet: offsets from (0, 0)
                    self._last[sysid] = (time.monotonic(), m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3,
                                         m.vx * 0.01, m.vy * 0.01, m.vz * 0.01)
            t = self.fleet.sim_time()
            while t >= next_sample:
                self._sample(next_sample)
                next_sample += 0.1
            self._stop.wait(0.01)
        for c in conns.values():
            with contextlib.suppress(Exception):
                c.close()

    def _sample(self, t: float) -> None:
        wall = self.fleet.launched_wall + t / self.fleet.cfg.speedup
        for sysid, (w, lat, lon, alt, vn, ve, vd) in self._last.items():
            dt = max(0.0, min(wall - w, 0.5)) * self.fleet.cfg.speedup
            dlat = math.degrees(vn * dt / 6_378_137.0)
            dlon = math.degrees(ve * dt / (6_378_137.0 * math.cos(math.radians(lat))))
            self.recorder.record(round(t, 2), sysid, lat + dlat, lon + dlon, alt - vd * dt)
            self.samples += 1

