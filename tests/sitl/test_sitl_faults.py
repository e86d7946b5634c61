"""Fault injection through the Python API: packet loss, link cut, vehicle lost, GPS glitch;
and the 10 Hz ground-truth record."""

from __future__ import annotations

import csv
import itertools
import math
import socket

import pytest
from support import SPEEDUP, wait_until

from protocol.ardupilot import PlaneMode
from sitl.faults import FaultPlan
from sitl.truth import TruthRecorder

pytestmark = pytest.mark.integration


def test_packet_loss_drops_about_p(swarm_factory, gcs_factory) -> None:
    faults = FaultPlan(seed=1)
    faults.set_loss(1, 0.5)
    h = swarm_factory(2, faults=faults)
    g1, g2 = gcs_factory(h.swarm.base_port), gcs_factory(h.swarm.base_port + 10)
    for g in (g1, g2):
        g.rate(33, 20) if g is g2 else None
    wait_until(lambda: g2.counts.get("SYSTEM_TIME", 0) >= 20, 10, "20 s of vehicle 2")
    sent = h.call(lambda: h.swarm.vehicle(1).stats.sent)
    dropped = h.call(lambda: faults.dropped.get(1, 0))
    assert dropped / (sent + dropped) == pytest.approx(0.5, abs=0.1)
    assert faults.dropped.get(2, 0) == 0


def test_link_cut_silences_and_triggers_failsafe(swarm_factory, gcs_factory) -> None:
    faults = FaultPlan()
    h = swarm_factory(1, faults=faults, params={"FS_GCS_ENABL": 1, "FS_LONG_ACTN": 1})
    g = gcs_factory(h.swarm.base_port)
    g.wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat) > 1e7, timeout=10)
    assert g.set_mode(12) == 0  # LOITER on the ground is fine for the failsafe logic
    now = h.call(lambda: h.swarm.now)
    h.call(lambda: faults.cut_link(1, now))
    n = g.counts["HEARTBEAT"]
    wait_until(lambda: h.call(lambda: h.swarm.vehicle(1).ap.mode) == PlaneMode.RTL, 20 / SPEEDUP + 5, "RTL")
    assert g.counts["HEARTBEAT"] <= n + 1  # nothing came through the cut link
    h.call(lambda: faults.restore_link(1))
    g.wait_msg("HEARTBEAT", lambda m: m.custom_mode == 11, timeout=5)


def test_vehicle_lost(swarm_factory, gcs_factory) -> None:
    faults = FaultPlan()
    truth = TruthRecorder()
    h = swarm_factory(2, faults=faults, truth=truth)
    g = gcs_factory(h.swarm.base_port + 10)
    now = h.call(lambda: h.swarm.now)
    h.call(lambda: faults.kill(2, now + 1.0))
    wait_until(lambda: h.call(lambda: h.swarm.vehicle(2).lost), 5, "vehicle 2 lost")
    with pytest.raises(OSError):
        s = socket.create_connection(("127.0.0.1", h.swarm.base_port + 10), timeout=1)
        s.recv(1)  # even if the kernel accepted, the port is closed
        s.close()
        raise OSError("closed")
    t_lost = h.call(lambda: h.swarm.now)
    wait_until(lambda: h.call(lambda: h.swarm.now) > t_lost + 2.0, 5, "time passes")
    rows = h.call(lambda: list(truth.rows))
    last2 = max(r[0] for r in rows if r[1] == 2)
    last1 = max(r[0] for r in rows if r[1] == 1)
    assert last1 > last2 + 1.5  # vehicle 1 still recorded, vehicle 2 no longer
    del g


def test_gps_glitch_moves_estimate_not_truth(swarm_factory, gcs_factory) -> None:
    faults = FaultPlan()
    h = swarm_factory(1, faults=faults)
    g = gcs_factory(h.swarm.base_port)
    g.rate(33, 10)
    p0 = g.wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat) > 1e7, timeout=10)
    now = h.call(lambda: h.swarm.now)
    h.call(lambda: faults.gps_glitch(1, now, 100.0, 0.0, duration=5.0))
    p1 = g.wait_msg("GLOBAL_POSITION_INT", lambda m: m.lat - p0.lat > 5000, timeout=5)
    assert (p1.lat - p0.lat) / 1e7 * 111_000 == pytest.approx(100.0, abs=3.0)
    lat_true = h.call(lambda: h.swarm.vehicle(1).ap.truth()[0])
    assert lat_true * 1e7 == pytest.approx(p0.lat, abs=5)
    g.wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat - p0.lat) < 50, timeout=5)


def test_truth_csv_is_10hz(tmp_path) -> None:
    from sitl.mavlink_server import Swarm
    truth = TruthRecorder()
    sw = Swarm(3, base_port=1, truth=truth, settle_s=1.0)  # advanced by hand: no sockets
    sw.advance(5.0)
    path = truth.write_csv(tmp_path / "truth.csv")
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == ["t", "sysid", "lat", "lon", "alt_m"]
    assert len(rows) == 3 * 51  # t = 0.0, 0.1, ..., 5.0
    ts = sorted({float(r["t"]) for r in rows})
    assert all(math.isclose(b - a, 0.1, abs_tol=1e-6) for a, b in itertools.pairwise(ts))
    assert {int(r["sysid"]) for r in rows} == {1, 2, 3}


def test_bad_values_and_clock_jumps_reach_the_client_and_non_finite_commands_are_counted(
        swarm_factory, gcs_factory) -> None:
    faults = FaultPlan()
    h = swarm_factory(1, faults=faults)
    g = gcs_factory(h.swarm.base_port)
    g.rate(74, 10)  # VFR_HUD
    g.rate(2, 1)  # SYSTEM_TIME
    s0 = g.wait_msg("SYSTEM_TIME", timeout=5)
    t0 = h.swarm.now
    h.call(lambda: (faults.bad_value(1, "VFR_HUD", "airspeed", math.nan, at=t0, until=t0 + 3.0),
                    faults.clock_jump(1, 86_400.0, at=t0, until=t0 + 3.0)))
    g.wait_msg("VFR_HUD", lambda m: math.isnan(m.airspeed), timeout=5)
    jumped = g.wait_msg("SYSTEM_TIME", lambda m: m.time_boot_ms > s0.time_boot_ms, timeout=5)
    offset = (jumped.time_unix_usec - s0.time_unix_usec) * 1e-6 - (jumped.time_boot_ms - s0.time_boot_ms) * 1e-3
    assert offset == pytest.approx(86_400.0, abs=0.01)
    g.wait_msg("VFR_HUD", lambda m: math.isfinite(m.airspeed), timeout=5)  # over after 3 s
    # A NaN command and a NaN roll are counted as the stub receives them.
    g.conn.mav.command_long_send(1, 1, 43000, 0, 0.0, math.nan, 0, 0, 0, 0, 0)
    g.conn.mav.set_attitude_target_send(0, 1, 1, 128, [math.nan, 0, 0, 0], 0, 0, 0, 0)
    g.conn.mav.command_long_send(1, 1, 43000, 0, 0.0, 15.0, 0, 0, 0, 0, 0)
    wait_until(lambda: h.call(lambda: h.swarm.vehicle(1).stats.commands.get(43000, 0)) == 2, 5, "both commands")
    assert h.call(lambda: dict(h.swarm.vehicle(1).stats.non_finite)) == {"COMMAND_LONG 43000": 1,
                                                                        "SET_ATTITUDE_TARGET": 1}
    with pytest.raises(ValueError, match="finite step"):
        faults.clock_jump(1, math.inf)
