"""The paper's whole mission on real ArduPlane SITL (ArduPilot's own firmware), judged from
ArduPlane's GLOBAL_POSITION_INT on SERIAL1, not from the daemons' logs.

This tier runs only where an ArduPlane SITL binary is named by $VLSWARM_ARDUPLANE (`.ci/run`
sets it to ../shared/ardupilot/arduplane when that exists); elsewhere it says why it skips.
Each run is the `vl-sitl demo --arduplane` a user would type: three instances in a
loopback-only network namespace, three vl-onboard, Zenoh, vl-gcs go.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.arduplane import ENV_BINARY

ROOT = Path(__file__).resolve().parents[2]
BINARY = os.environ.get(ENV_BINARY)
# 1x by default: at 3x on 2 cores the instances, the daemons and Zenoh saturate the machine, and
# the team sometimes stays in Phase 3 (README, Figures); VLSWARM_ARDUPLANE_SPEEDUPS=1,3 runs both.
SPEEDUPS = [float(x) for x in os.environ.get("VLSWARM_ARDUPLANE_SPEEDUPS", "1").split(",") if x.strip()]

pytestmark = [
    pytest.mark.arduplane,
    pytest.mark.skipif(not BINARY, reason=f"no ArduPlane SITL: set ${ENV_BINARY} to its binary to run this tier"),
]


def _fly(out: Path, speedup: float) -> dict:
    r = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "demo", "--arduplane", str(BINARY), "--speedup", f"{speedup:g}",
         "--out", str(out), "--timeout", "1200"],
        capture_output=True, text=True, timeout=1800 / speedup + 300, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-3000:]
    return json.loads((out / "report.json").read_text())


@pytest.mark.timeout(2400)
@pytest.mark.parametrize("speedup", SPEEDUPS)
def test_paper_mission_on_arduplane(tmp_path: Path, speedup: float) -> None:
    rep = _fly(tmp_path / "run", speedup)
    assert rep["completed"]
    tr = rep["transitions"]
    assert tr["1"] < tr["2"] < tr["3"] < tr["4"]
    f = rep["formation"]["pair_error_m"]
    # The target is 3 m; measured 2.08-3.37 m (README, Figures), so CI holds the mission to
    # 4 m, a regression guard that does not fail on a good run.
    assert f["p95"] <= 4.0, f
    assert rep["min_separation_m"] >= 10.0
    assert rep["excursion_m"]["max_m"] <= rep["excursion_m"]["turn_radius_m"] + 10.0  # confined
    # Every daemon lived to the end and was not refused command after command.
    for k in (1, 2, 3):
        d = json.loads((tmp_path / "run" / "logs" / f"daemon-{k}.json").read_text())
        assert d["ticks"] > 0
        assert sum(d["command_nacks"].values()) <= 30, d["command_nacks"]
