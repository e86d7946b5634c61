"""``vl-sitl vehicles`` as a real process: ports, truth.csv, clean flag errors."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
from support import PAPER, Gcs, free_base_port

pytestmark = pytest.mark.integration

CMD = [sys.executable, "-c", "from sitl.cli import run; run()"]


def test_vehicles_process_serves_and_writes_truth(tmp_path) -> None:
    base = free_base_port(2)
    truth = tmp_path / "truth.csv"
    p = subprocess.Popen([*CMD, "vehicles", "-n", "2", "--base-port", str(base), "--speedup", "10",
                          "--settle", "2", "--truth", str(truth), "--gps-noise", "1.5",
                          "--wind", "5,270", "--loss", "2:0.1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "2 vehicles" in p.stdout.readline()
        gs = [Gcs(base), Gcs(base + 10)]
        assert [g.target for g in gs] == [1, 2]
        gs[0].wait_msg("GLOBAL_POSITION_INT", lambda m: abs(m.lat) > 1e7, timeout=10)
        for g in gs:
            g.close()
    finally:
        p.terminate()
        _, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    rows = list(csv.DictReader(truth.open()))
    assert {int(r["sysid"]) for r in rows} == {1, 2}
    assert len(rows) > 20


@pytest.mark.parametrize("args, flag", [
    (["-n", "0"], "-n"),
    (["--speedup", "-3"], "--speedup"),
    (["--speedup", "fast"], "--speedup"),
    (["--home", "95,0,0"], "--home"),
    (["--wind", "5"], "--wind"),
    (["--loss", "1:1.5"], "--loss"),
    (["--cut", "1"], "--cut"),
    (["--kill", "x@3"], "--kill"),
    (["--gps-glitch", "1@3"], "--gps-glitch"),
    (["--base-port", "70000"], "--base-port"),
    (["-n", "100", "--base-port", "65000"], "--base-port"),
    (["--param", "NO_SUCH_PARAM=1"], "--param"),
    (["--param", "FS_GCS_ENABL"], "--param"),
    (["--param", "FS_LONG_TIMEOUT=nan"], "--param"),
])
def test_flag_errors_are_one_line(args: list[str], flag: str) -> None:
    r = subprocess.run([*CMD, "vehicles", *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_param_sets_the_failsafe_as_arduplane_types_it() -> None:
    """`--param` is the stub's --defaults: the daemon reads FS_GCS_ENABL = 1 (INT8), as on ArduPlane."""
    from pymavlink import mavutil

    base = free_base_port(1)
    p = subprocess.Popen([*CMD, "vehicles", "--base-port", str(base), "--speedup", "10", "--param", "FS_GCS_ENABL=1",
                          "--param", "fs_long_timeout=7.5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "1 vehicles" in p.stdout.readline()
        g = Gcs(base)
        got = {}
        for name in ("FS_GCS_ENABL", "FS_LONG_TIMEOUT", "FS_LONG_ACTN"):
            g.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            m = g.wait_msg("PARAM_VALUE", lambda m, n=name: m.param_id == n, timeout=10)
            got[name] = (m.param_value, m.param_type)
        g.close()
    finally:
        p.terminate()
        p.communicate(timeout=10)
    M = mavutil.mavlink
    assert got == {"FS_GCS_ENABL": (1.0, M.MAV_PARAM_TYPE_INT8), "FS_LONG_TIMEOUT": (7.5, M.MAV_PARAM_TYPE_REAL32),
                   "FS_LONG_ACTN": (0.0, M.MAV_PARAM_TYPE_INT8)}


def test_port_in_use_is_a_clean_error() -> None:
    import socket
    base = free_base_port(1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", base))
        s.listen()
        r = subprocess.run([*CMD, "vehicles", "--base-port", str(base)], capture_output=True,
                           text=True, timeout=30)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_sim_refuses_a_bad_mission_in_one_line(tmp_path) -> None:
    # The origin at (0, 0) alone is a warning; with it a 61 m/s envelope: one line, the refusal.
    text = PAPER.read_text().replace("lat = 43.5637", "lat = 0.0").replace("lon = 1.4800", "lon = 0.0")
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("airspeed_max = 22.0", "airspeed_max = 61.0"))
    r = subprocess.run([*CMD, "sim", "--mission", str(bad), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "envelope.airspeed_max = 61: outside 5..60 m/s" in lines[0], r.stderr
    assert "bad.toml" in lines[0] and "Traceback" not in r.stderr + r.stdout
    assert not (tmp_path / "out").exists()  # refused before anything was simulated


def test_sim_checks_the_mission_for_the_team_of_n(tmp_path) -> None:
    # waiting.M = 3 divides the file's team of 3, not the 4 of -n 4.
    m = tmp_path / "m3.toml"
    m.write_text(PAPER.read_text().replace("omega0 = 0.25 ", "M = 3\nomega0 = 0.25 "))
    r = subprocess.run([*CMD, "sim", "--mission", str(m), "-n", "4", "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "waiting.M = 3: must be a divisor of N = 4" in lines[0] and "-n 4" in lines[0], r.stderr
    assert "Traceback" not in r.stderr + r.stdout
