"""GPS loss: the fix goes (GPS_RAW_INT fix type 1, no satellites), the estimator dead-reckons on;
from the Python API and from ``vl-sitl vehicles --gps-loss``."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys

import pytest

from protocol.ardupilot import MavResult, PlaneMode
from sitl.cli_vehicles import add_arguments
from sitl.faults import FaultPlan, GpsLoss, parse_gps_loss
from sitl.mavlink_server import MSG_GLOBAL_POSITION_INT, MSG_GPS_RAW_INT, Swarm


def _swarm(faults: FaultPlan) -> Swarm:
    return Swarm(1, base_port=1, faults=faults, settle_s=2.0)  # advanced by hand: no sockets


def test_gps_loss_drops_the_fix_then_restores_it() -> None:
    faults = FaultPlan()
    faults.gps_loss(1, at=10.0, until=15.0)
    sw = _swarm(faults)
    v = sw.vehicle(1)
    sw.advance(9.9)
    before = v.build(MSG_GPS_RAW_INT)
    assert before.fix_type == 3 and before.lat != 0
    sw.advance(12.0)
    raw, gpi = v.build(MSG_GPS_RAW_INT), v.build(MSG_GLOBAL_POSITION_INT)
    assert (raw.fix_type, raw.satellites_visible, raw.lat, raw.lon) == (1, 0, 0, 0)
    assert gpi.lat != 0 and gpi.lon != 0  # the estimate goes on
    # Modes that need a position still work, as on an EKF dead-reckoning on airspeed.
    assert v.ap.set_mode(PlaneMode.LOITER, sw.now) == MavResult.ACCEPTED
    sw.advance(15.0)
    assert v.build(MSG_GPS_RAW_INT).fix_type == 3
    assert not faults.gps_lost(1, 15.0) and faults.gps_lost(1, 14.99) and not faults.gps_lost(2, 12.0)


def test_gps_loss_without_end_lasts() -> None:
    faults = FaultPlan()
    faults.gps_loss(1, at=3.0)
    assert faults.gps_lost(1, 1e6)
    with pytest.raises(ValueError):
        faults.gps_loss(1, at=5.0, until=5.0)


@pytest.mark.parametrize("text, expected", [
    ("1@30", GpsLoss(1, 30.0, math.inf)),
    ("2@30:10", GpsLoss(2, 30.0, 10.0)),
])
def test_parse_gps_loss(text: str, expected: GpsLoss) -> None:
    assert parse_gps_loss(text) == expected


@pytest.mark.parametrize("text", ["1", "1@", "0@3", "1@-1", "1@3:0", "1@3:-2", "1@3:x"])
def test_parse_gps_loss_refuses(text: str) -> None:
    with pytest.raises(ValueError):
        parse_gps_loss(text)


def test_flag_is_parsed_and_repeatable() -> None:
    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args(["--gps-loss", "1@30:5", "--gps-loss", "2@40"])
    assert a.gps_loss == [GpsLoss(1, 30.0, 5.0), GpsLoss(2, 40.0)]


def test_bad_flag_is_one_line() -> None:
    r = subprocess.run([sys.executable, "-c", "from sitl.cli import run; run()", "vehicles", "--gps-loss", "1@3:0"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--gps-loss" in lines[0] and "Traceback" not in r.stderr
