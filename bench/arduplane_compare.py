"""The stub vehicle against real ArduPlane SITL: one probe sequence flown by both, one table.

The sequence (simulated time, driven by each vehicle's own clock):

1. boot without a GCS heartbeat, FS_GCS_ENABL = 1 set at once: does the aircraft enter the
   GCS failsafe on the ground; parameter types of TKOFF_ALT, FS_*, ROLL_LIMIT_DEG, AIRSPEED_*;
   TKOFF_ALT = 60.7 read back;
2. heartbeats from sysid 255 (FS_GCS_ENABL back to 0), TAKEOFF mode, ARM every second until
   accepted (boot-to-arm), climb to TKOFF_ALT (time to the 60 m layer);
3. DO_REPOSITION 300 m east (loiter radius 60 asked): steady loiter at AIRSPEED_CRUISE, then
   GUIDED_CHANGE_SPEED 15 and loiter again; GUIDED_CHANGE_ALTITUDE +20 m and back;
4. forced roll (SET_ATTITUDE_TARGET, roll only) 0 / 20 / 0 / 25 / 0 / 30 / 0 deg at 15 m/s;
5. forced roll -20 deg with airspeed steps 15 -> 18 -> 13 -> 15 (GUIDED_CHANGE_SPEED);
6. release: no more attitude targets; ArduPlane falls back to loitering its guided point.

The stub is an in-process :class:`sitl.autopilot.Autopilot` stepped in lockstep; ArduPlane is
the binary named by ``$VLSWARM_ARDUPLANE`` (default /work/shared/ardupilot/arduplane), run with
its own ``plane.parm`` in a loopback-only network namespace: the bench re-executes itself under
``unshare -rn`` when it sees any interface but ``lo``.

    python bench/arduplane_compare.py [--speedup 3] [--no-arduplane] [--save DIR] [--load DIR]

``--save DIR`` keeps both logs (JSON); ``--load DIR`` re-uses a saved ArduPlane log instead of
flying it again (the stub is always flown: it takes a second).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol.ardupilot import MavCmd, ModeFlag, ParamType, PlaneMode
from sitl.autopilot import Autopilot

HOME = (43.5637, 1.4800, 150.0)
DEFAULT_BINARY = "/work/shared/ardupilot/arduplane"
LAYER = 60.0  # m above home: the paper's lowest layer, and TKOFF_ALT
TICK = 0.1  # s of simulated time between two actions of the sequence
PARAMS = ("TKOFF_ALT", "FS_GCS_ENABL", "FS_LONG_TIMEOUT", "FS_LONG_ACTN", "FS_SHORT_ACTN",
          "ROLL_LIMIT_DEG", "AIRSPEED_MIN", "AIRSPEED_MAX", "AIRSPEED_CRUISE", "WP_LOITER_RAD",
          "TECS_CLMB_MAX", "TECS_SINK_MAX", "MAV_GCS_SYSID", "ARMING_CHECK")
PT_NAMES = {int(t): t.name for t in ParamType}
# plane.parm's values of the parameters the stub has (the rest are ArduPlane defaults).
PLANE_PARM = {"AIRSPEED_CRUISE": 22.0, "ROLL_LIMIT_DEG": 65.0, "AIRSPEED_MIN": 10.0,
              "AIRSPEED_MAX": 30.0, "WP_LOITER_RAD": 80.0}

CMD_ARM, CMD_SET_MODE, CMD_REPOSITION = MavCmd.COMPONENT_ARM_DISARM, MavCmd.DO_SET_MODE, MavCmd.DO_REPOSITION
CMD_SPEED, CMD_ALT = MavCmd.GUIDED_CHANGE_SPEED, MavCmd.GUIDED_CHANGE_ALTITUDE
MODE_TAKEOFF, MODE_GUIDED = PlaneMode.TAKEOFF, PlaneMode.GUIDED
ROLL_ONLY = 0b11000110  # SET_ATTITUDE_TARGET type_mask: attitude used, roll only


# ---------------------------------------------------------------------- the two vehicles
class StubLink:
    """The stub autopilot in-process: commands are calls, time advances by lockstep."""

    name = "stub"

    def __init__(self) -> None:
        self.ap = Autopilot(1, HOME, heading_deg=0.0, params=dict(PLANE_PARM))
        self.samples: list[dict] = []
        self.texts: list[tuple[float, str]] = []
        self.hb = False

    def t(self) -> float:
        return self.ap.now - self.ap.boot_time

    def advance(self, dt: float) -> None:
        ap = self.ap
        end = ap.now + dt
        while ap.now < end - 1e-9:
            ap.advance_to(min(end, ap.now + 0.05))
            if self.hb:
                ap.gcs_heartbeat(255, ap.now)
            while ap.statustext:
                self.texts.append((self.t(), ap.statustext.popleft()[1]))
            tel = ap.telemetry()
            self.samples.append(dict(
                t=self.t(), lat=tel.lat, lon=tel.lon, alt=tel.alt_rel, vn=tel.vn, ve=tel.ve,
                vz=-tel.vd, roll=math.degrees(tel.roll), aspd=tel.airspeed, mode=tel.mode,
                armed=tel.armed, fix=tel.fix_type, home=tel.home_set))

    def command(self, cmd: int, p: tuple, is_int: bool = False, frame: int = 3) -> int | None:
        p7 = tuple(p) + (0.0,) * (7 - len(p))
        return self.ap.handle_command(cmd, p7, is_int=is_int, frame=frame, now=self.ap.now)

    def roll(self, deg: float) -> None:
        q = (math.cos(math.radians(deg) / 2), math.sin(math.radians(deg) / 2), 0.0, 0.0)
        self.ap.set_attitude_target(ROLL_ONLY, q)

    def param(self, name: str, value: float | None = None) -> tuple[float, int] | None:
        if value is not None:
            self.ap.set_param(name, value)
        v = self.ap.get_param(name)
        return None if v is None else (v, self.ap.param_type(name))

    def close(self) -> None:
        pass


class ArduLink:
    """ArduPlane SITL over MAVLink TCP: its time is the time_boot_ms of what it sends."""

    name = "ArduPlane"

    def __init__(self, binary: str, speedup: float) -> None:
        from pymavlink import mavutil

        self.dir = tempfile.mkdtemp(prefix="ap_compare_")
        parm = Path(binary).with_name("plane.parm")
        self.proc = subprocess.Popen(
            [binary, "-I", "0", "--model", "plane", "--speedup", str(speedup), "--defaults",
             str(parm), "--sysid", "1", "--home", ",".join(f"{x:g}" for x in HOME) + ",0", "-w",
             "--serial0", "tcp:0", "--start-time", str(int(time.time()))],
            cwd=self.dir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.m = None
        deadline = time.time() + 30
        while self.m is None:
            try:
                socket.create_connection(("127.0.0.1", 5760), timeout=1).close()
                self.m = mavutil.mavlink_connection("tcp:127.0.0.1:5760", source_system=255,
                                                    autoreconnect=False)
            except OSError:
                if time.time() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("ArduPlane SITL did not open TCP 5760") from None
                time.sleep(0.2)
        self.m.wait_heartbeat(timeout=30)
        for msgid, hz in ((33, 10), (30, 20), (74, 10), (24, 5), (242, 1)):
            self.m.mav.command_long_send(1, 1, 511, 0, msgid, 1e6 / hz, 0, 0, 0, 0, 0)
        self.st: dict = {}
        self.samples: list[dict] = []
        self.texts: list[tuple[float, str]] = []
        self.acks: dict[int, int] = {}
        self.params: dict[str, tuple[float, int]] = {}
        self.hb = False
        self._hb_wall = 0.0
        self.now = 0.0
        self._pump(0.5)

    def t(self) -> float:
        return self.now

    def _pump(self, wall: float) -> None:
        end = time.time() + wall
        while True:
            if self.hb and time.time() - self._hb_wall > 0.2:
                self._hb_wall = time.time()
                self.m.mav.heartbeat_send(6, 8, 0, 0, 0)
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                self._on(msg)
            if time.time() >= end:
                return

    def _on(self, msg) -> None:
        typ = msg.get_type()
        st = self.st
        if hasattr(msg, "time_boot_ms"):
            self.now = max(self.now, msg.time_boot_ms / 1000.0)
        if typ == "GLOBAL_POSITION_INT":
            a, h, g = st.get("att"), st.get("hud"), st.get("gps")
            self.samples.append(dict(
                t=msg.time_boot_ms / 1000.0, lat=msg.lat * 1e-7, lon=msg.lon * 1e-7,
                alt=msg.relative_alt / 1000.0, vn=msg.vx / 100.0, ve=msg.vy / 100.0,
                vz=-msg.vz / 100.0, roll=math.degrees(a.roll) if a else 0.0,
                aspd=h.airspeed if h else 0.0, mode=st.get("mode"), armed=st.get("armed", False),
                fix=g.fix_type if g else 0, home="home" in st))
        elif typ == "ATTITUDE":
            st["att"] = msg
            self.samples_att = getattr(self, "samples_att", [])
            self.samples_att.append((msg.time_boot_ms / 1000.0, math.degrees(msg.roll)))
        elif typ == "VFR_HUD":
            st["hud"] = msg
        elif typ == "GPS_RAW_INT":
            st["gps"] = msg
        elif typ == "HOME_POSITION":
            st["home"] = msg
        elif typ == "HEARTBEAT" and msg.get_srcSystem() == 1:
            st["mode"] = msg.custom_mode
            st["armed"] = bool(msg.base_mode & ModeFlag.SAFETY_ARMED)
        elif typ == "STATUSTEXT":
            self.texts.append((self.now, msg.text))
        elif typ == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif typ == "PARAM_VALUE":
            self.params[msg.param_id] = (msg.param_value, msg.param_type)

    def advance(self, dt: float) -> None:
        end = self.now + dt
        while self.now < end:
            if self.proc.poll() is not None:
                raise RuntimeError("ArduPlane SITL exited")
            self._pump(0.01)

    def command(self, cmd: int, p: tuple, is_int: bool = False, frame: int = 3) -> int | None:
        p7 = list(p) + [0.0] * (7 - len(p))
        self.acks.pop(cmd, None)
        if is_int:
            self.m.mav.command_int_send(1, 1, frame, cmd, 0, 0, *p7[:4], int(p7[4] * 1e7),
                                        int(p7[5] * 1e7), p7[6])
        else:
            self.m.mav.command_long_send(1, 1, cmd, 0, *p7)
        t_end = self.now + 2.0
        while cmd not in self.acks and self.now < t_end:
            self._pump(0.02)
        return self.acks.get(cmd)

    def roll(self, deg: float) -> None:
        q = [math.cos(math.radians(deg) / 2), math.sin(math.radians(deg) / 2), 0.0, 0.0]
        self.m.mav.set_attitude_target_send(0, 1, 1, ROLL_ONLY, q, 0, 0, 0, 0)

    def param(self, name: str, value: float | None = None) -> tuple[float, int] | None:
        self.params.pop(name, None)
        if value is not None:
            self.m.mav.param_set_send(1, 1, name.encode(), value, 9)  # ArduPilot keeps its own type
        else:
            self.m.mav.param_request_read_send(1, 1, name.encode(), -1)
        t_end = self.now + 3.0
        while name not in self.params and self.now < t_end:
            self._pump(0.02)
        return self.params.get(name)

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        shutil.rmtree(self.dir, ignore_errors=True)


# ---------------------------------------------------------------------- the sequence
def fly(v) -> dict:
    """Fly the probe sequence on ``v``; returns the log (samples, events, marks)."""
    ev: dict = {"marks": {}, "params": {}}
    marks = ev["marks"]

    def mark(name: str) -> None:
        marks[name] = v.t()

    def run(dur: float, roll: float | None = None) -> None:
        end = v.t() + dur
        while v.t() < end:
            if roll is not None:
                v.roll(roll)
            v.advance(TICK)

    def until(cond, timeout: float) -> bool:
        end = v.t() + timeout
        while v.t() < end:
            if cond():
                return True
            v.advance(TICK)
        return False

    last = lambda: v.samples[-1] if v.samples else {}  # noqa: E731
    run(1.0)
    for name in PARAMS:
        r = v.param(name)
        if r is not None:
            ev["params"][name] = r
    v.param("FS_GCS_ENABL", 1)
    mark("fs_enabled")
    run(max(3.0, 8.0 - v.t()))  # ArduPlane's timer runs from 1.7 s after boot, 5 s
    ev["mode_without_gcs"] = last().get("mode")
    v.hb = True
    run(2.0)
    ev["mode_after_gcs"] = last().get("mode")
    v.param("FS_GCS_ENABL", 0)
    ev["tkoff_alt_60.7"] = v.param("TKOFF_ALT", 60.7)
    v.param("TKOFF_ALT", LAYER)
    until(lambda: last().get("fix", 0) >= 3, 60)
    mark("gps_fix")
    until(lambda: abs(last().get("lat", 0.0) - HOME[0]) < 0.01, 90)
    mark("position_valid")
    ev["lat_before_origin"] = next((s["lat"] for s in v.samples if s["lat"] != 0.0), 0.0)
    until(lambda: last().get("home"), 30)
    mark("home")
    while last().get("mode") != MODE_TAKEOFF and v.t() < 120:
        v.command(CMD_SET_MODE, (1, MODE_TAKEOFF))
        run(1.0)
    while not last().get("armed") and v.t() < 150:
        res = v.command(CMD_ARM, (1,))
        if res == 0:
            break
        run(1.0)
    until(lambda: last().get("armed"), 5)
    mark("armed")
    until(lambda: last().get("alt", 0.0) >= LAYER - 3.0, 120)
    mark("at_layer")
    run(15.0)
    mark("takeoff_end")
    s = last()
    east = s["lon"] + 300.0 / (111320.0 * math.cos(math.radians(HOME[0])))
    ev["guided_point"] = (s["lat"], east)
    v.command(CMD_REPOSITION, (-1, 1, 60, 0, s["lat"], east, HOME[2] + LAYER), True, 5)
    until(lambda: last().get("mode") == MODE_GUIDED, 10)
    mark("guided")
    run(80.0)
    mark("loiter_cruise_end")
    v.command(CMD_SPEED, (0, 15, 0))
    run(60.0)
    mark("loiter15_end")
    v.command(CMD_ALT, (0, 0, 0, 0, 0, 0, HOME[2] + LAYER + 20.0), True, 5)
    mark("alt_up")
    run(35.0)
    v.command(CMD_ALT, (0, 0, 0, 0, 0, 0, HOME[2] + LAYER), True, 5)
    mark("alt_down")
    run(35.0)
    mark("alt_end")
    for bank in (20, 25, 30):
        mark(f"roll0_{bank}")
        run(8.0, 0.0)
        mark(f"roll{bank}")
        run(20.0, float(bank))
    mark("roll_end")
    run(8.0, 0.0)
    mark("steady15")
    run(15.0, -20.0)
    for spd in (18, 13, 15):
        v.command(CMD_SPEED, (0, spd, 0))
        mark(f"speed{spd}")
        run(20.0 if spd != 15 else 10.0, -20.0)
    mark("release")
    run(40.0)
    mark("end")
    ev["samples"] = v.samples
    ev["att"] = getattr(v, "samples_att", None)
    ev["texts"] = v.texts
    return ev


# ---------------------------------------------------------------------- the metrics
def _seg(log: dict, a: str, b: str, skip: float = 0.0) -> list[dict]:
    m = log["marks"]
    return [s for s in log["samples"] if m[a] + skip <= s["t"] < m[b]]


def _ne(s: dict) -> tuple[float, float]:
    return ((s["lat"] - HOME[0]) * 111320.0,
            (s["lon"] - HOME[1]) * 111320.0 * math.cos(math.radians(HOME[0])))


def _circle(rows: list[dict]) -> float:
    """Radius of the least-squares circle through the positions (m)."""
    pts = np.array([_ne(s) for s in rows])
    x, y = pts[:, 0], pts[:, 1]
    a = np.c_[2 * x, 2 * y, np.ones(len(x))]
    cx, cy, c = np.linalg.lstsq(a, x**2 + y**2, rcond=None)[0]
    return float(math.sqrt(c + cx**2 + cy**2))


def _rate(rows: list[dict]) -> float:
    """Mean course rate (deg/s) over the rows."""
    t = np.array([s["t"] for s in rows])
    crs = np.unwrap([math.atan2(s["ve"], s["vn"]) for s in rows])
    return float(math.degrees(np.polyfit(t, crs, 1)[0]))


def _step(t: np.ndarray, y: np.ndarray, y0: float, y1: float) -> tuple[float, float, float]:
    """(time to 63 %, time to 90 %, overshoot as a fraction of the step) of a step y0 -> y1."""
    frac = (y - y0) / (y1 - y0)
    t63 = next((ti for ti, f in zip(t, frac, strict=True) if f >= 0.632), math.nan)
    t90 = next((ti for ti, f in zip(t, frac, strict=True) if f >= 0.9), math.nan)
    return t63 - t[0] if t63 == t63 else t63, t90 - t[0] if t90 == t90 else t90, float(frac.max() - 1.0)


def metrics(log: dict) -> dict[str, str]:
    m, out = log["marks"], {}
    smp = log["samples"]
    first = lambda f: next((s["t"] for s in smp if f(s)), math.nan)  # noqa: E731
    out["boot to GPS fix, s"] = f"{first(lambda s: s['fix'] >= 3):.1f}"
    out["boot to position valid, s"] = f"{first(lambda s: abs(s['lat'] - HOME[0]) < 0.01):.1f}"
    out["boot to home set, s"] = f"{first(lambda s: s['home']):.1f}"
    out["lat before the origin, deg"] = f"{log['lat_before_origin']:.2e}"
    out["boot to arming accepted, s"] = f"{first(lambda s: s['armed']):.1f}"
    names = {int(m): m.name for m in (PlaneMode.MANUAL, PlaneMode.RTL, PlaneMode.TAKEOFF, PlaneMode.GUIDED)}
    out["mode 3 s after FS_GCS_ENABL=1, no GCS"] = names.get(log["mode_without_gcs"], str(log["mode_without_gcs"]))
    out["mode after GCS heartbeats"] = names.get(log["mode_after_gcs"], str(log["mode_after_gcs"]))
    tk = log.get("tkoff_alt_60.7")
    out["TKOFF_ALT 60.7 reads back"] = f"{tk[0]:g} ({PT_NAMES.get(tk[1], tk[1])})" if tk else "-"
    for name, (val, typ) in sorted(log["params"].items()):
        out[f"param {name}"] = f"{val:g} {PT_NAMES.get(typ, typ)}"
    climb = [s for s in log["samples"] if m["armed"] <= s["t"] < m["at_layer"]]
    out["take-off: arm to 57 m, s"] = f"{m['at_layer'] - m['armed']:.1f}"
    if climb:
        air = [s for s in climb if s["alt"] > 5.0]
        if air:
            rate = (air[-1]["alt"] - air[0]["alt"]) / max(air[-1]["t"] - air[0]["t"], 1e-6)
            out["take-off: climb rate above 5 m, m/s"] = f"{rate:.2f}"
        out["take-off: max airspeed, m/s"] = f"{max(s['aspd'] for s in climb):.1f}"
    post = _seg(log, "at_layer", "takeoff_end", 5.0)
    out["after take-off: alt, m"] = f"{np.mean([s['alt'] for s in post]):.1f}"
    lo = _seg(log, "guided", "loiter_cruise_end", 45.0)
    out["loiter at cruise: airspeed, m/s"] = f"{np.mean([s['aspd'] for s in lo]):.1f}"
    out["loiter at cruise: radius (asked 60), m"] = f"{_circle(lo):.0f}"
    out["loiter at cruise: max |roll|, deg"] = f"{max(abs(s['roll']) for s in lo):.0f}"
    lo = _seg(log, "loiter_cruise_end", "loiter15_end", 30.0)
    out["loiter at 15 m/s: radius, m"] = f"{_circle(lo):.0f}"
    out["loiter at 15 m/s: mean |roll|, deg"] = f"{np.mean([abs(s['roll']) for s in lo]):.0f}"
    for a, b, y0, y1, label in (("alt_up", "alt_down", LAYER, LAYER + 20.0, "+20"),
                                ("alt_down", "alt_end", LAYER + 20.0, LAYER, "-20")):
        rows = _seg(log, a, b)
        t = np.array([s["t"] for s in rows])
        y = np.array([s["alt"] for s in rows])
        y0 = y[0]
        t63, t90, ov = _step(t, y, y0, y1)
        vz = max(abs(s["vz"]) for s in rows)
        out[f"GUIDED_CHANGE_ALTITUDE {label} m: 63 % / 90 %, s"] = f"{t63:.1f} / {t90:.1f}"
        out[f"GUIDED_CHANGE_ALTITUDE {label} m: overshoot, m / max |vz|"] = f"{ov * 20:.1f} / {vz:.1f}"
    att = log.get("att")
    for bank in (20, 25, 30):
        rows = _seg(log, f"roll{bank}", f"roll0_{bank + 5}" if bank < 30 else "roll_end", 10.0)
        rate = _rate(rows)
        v = np.mean([s["aspd"] for s in rows])
        ideal = math.degrees(9.80665 * math.tan(math.radians(bank)) / v)
        gs = np.mean([math.hypot(s["vn"], s["ve"]) for s in rows])
        out[f"forced roll {bank}: turn rate, deg/s"] = f"{rate:.2f}"
        out[f"forced roll {bank}: rate / (g tan(bank)/V)"] = f"{rate / ideal:.3f}"
        out[f"forced roll {bank}: radius, m"] = f"{gs / math.radians(abs(rate)):.0f}"
        out[f"forced roll {bank}: roll held, deg"] = f"{np.mean([s['roll'] for s in rows]):.1f}"
        t0 = m[f"roll{bank}"]
        if att:
            ts = np.array([a for a, _ in att if t0 <= a < t0 + 3.0])
            ys = np.array([r for a, r in att if t0 <= a < t0 + 3.0])
        else:
            rr = [s for s in log["samples"] if t0 <= s["t"] < t0 + 3.0]
            ts, ys = np.array([s["t"] for s in rr]), np.array([s["roll"] for s in rr])
        ts = np.r_[t0, ts]
        ys = np.r_[ys[0], ys]
        t63, t90, ov = _step(ts, ys, 0.0, float(bank))
        out[f"roll step 0 -> {bank}: 63 % / 90 %, s"] = f"{t63:.2f} / {t90:.2f}"
        out[f"roll step 0 -> {bank}: overshoot, %"] = f"{ov * 100:.0f}"
    for a, b, y0, y1 in (("speed18", "speed13", 15.0, 18.0), ("speed13", "speed15", 18.0, 13.0)):
        rows = _seg(log, a, b)
        t = np.array([s["t"] for s in rows])
        y = np.array([s["aspd"] for s in rows])
        t63, t90, ov = _step(t, y, y0, y1)
        out[f"airspeed {y0:g} -> {y1:g}: 63 % / 90 %, s"] = f"{t63:.1f} / {t90:.1f}"
        out[f"airspeed {y0:g} -> {y1:g}: overshoot, m/s"] = f"{ov * abs(y1 - y0):.2f}"
        out[f"airspeed {y0:g} -> {y1:g}: final 5 s, m/s"] = f"{np.mean(y[t > t[-1] - 5]):.2f}"
        alt = np.array([s["alt"] for s in rows])
        out[f"airspeed {y0:g} -> {y1:g}: altitude excursion, m"] = f"{alt.max() - alt.min():.1f}"
        gs = np.array([math.hypot(s["vn"], s["ve"]) for s in rows])
        out[f"airspeed {y0:g} -> {y1:g}: max |gs - airspeed|, m/s"] = f"{np.max(np.abs(gs - y)):.1f}"
    steady = _seg(log, "steady15", "speed18", 8.0)
    out["forced -20 at 15 m/s: airspeed / alt std"] = (
        f"{np.mean([s['aspd'] for s in steady]):.2f} / {np.std([s['alt'] for s in steady]):.2f}")
    rel = _seg(log, "release", "end")
    t_rel = m["release"]
    r0 = rel[0]["roll"]
    moved = next((s["t"] - t_rel for s in rel if abs(s["roll"] - r0) > 5.0), math.nan)
    out["release: roll leaves the forced value after, s"] = f"{moved:.1f}"
    late = [s for s in rel if s["t"] > t_rel + 20.0]
    gn, ge = log["guided_point"]
    cn, ce = _ne({"lat": gn, "lon": ge})
    d = [math.hypot(_ne(s)[0] - cn, _ne(s)[1] - ce) for s in late]
    out["release: distance to guided point 20-40 s after, m"] = f"{min(d):.0f}-{max(d):.0f}"
    return out


# ---------------------------------------------------------------------- main
def _only_loopback() -> bool:
    return all(name == "lo" for _, name in socket.if_nameindex())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=3.0, help="ArduPlane SITL speedup (default 3)")
    ap.add_argument("--no-arduplane", action="store_true", help="fly the stub only")
    ap.add_argument("--save", type=Path, metavar="DIR", help="write stub.json and arduplane.json there")
    ap.add_argument("--load", type=Path, metavar="DIR", help="read arduplane.json from there instead of flying it")
    args = ap.parse_args(argv)
    binary = os.environ.get("VLSWARM_ARDUPLANE", DEFAULT_BINARY)
    want_ap = not args.no_arduplane and args.load is None and Path(binary).is_file()
    if want_ap and not _only_loopback() and not os.environ.get("VLSWARM_IN_NETNS"):
        if not shutil.which("unshare"):
            print("arduplane_compare: error: needs unshare for a loopback-only namespace", file=sys.stderr)
            return 2
        env = dict(os.environ, VLSWARM_IN_NETNS="1")
        cmd = " ".join(["exec", sys.executable, *map(_q, [__file__, *(argv or sys.argv[1:])])])
        return subprocess.call(["unshare", "-rn", "sh", "-c", f"ip link set lo up; {cmd}"], env=env)
    logs: dict[str, dict] = {}
    t0 = time.perf_counter()
    logs["stub"] = fly(StubLink())
    print(f"stub flown in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if args.load is not None:
        logs["ArduPlane"] = json.loads((args.load / "arduplane.json").read_text())
    elif want_ap:
        if not _only_loopback():
            print("arduplane_compare: error: not in a loopback-only namespace", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        link = ArduLink(binary, args.speedup)
        try:
            logs["ArduPlane"] = fly(link)
        finally:
            link.close()
        print(f"ArduPlane flown in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.save is not None:
        args.save.mkdir(parents=True, exist_ok=True)
        for k, log in logs.items():
            (args.save / f"{k.lower()}.json").write_text(json.dumps(log))
    table = {k: metrics(log) for k, log in logs.items()}
    cols = list(table)
    rows = list(dict.fromkeys(r for t in table.values() for r in t))
    w = max(len(r) for r in rows)
    print(f"| {'metric':<{w}} | " + " | ".join(f"{c:>14}" for c in cols) + " |")
    print(f"|{'-' * (w + 2)}|" + "|".join("-" * 16 for _ in cols) + "|")
    for r in rows:
        print(f"| {r:<{w}} | " + " | ".join(f"{table[c].get(r, '-'):>14}" for c in cols) + " |")
    return 0


def _q(s: str) -> str:
    return "'" + str(s).replace("'", "'\\''") + "'"


if __name__ == "__main__":
    sys.exit(main())
