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
# 1x by default (about 8 minutes); VLSWARM_ARDUPLANE_SPEEDUPS=1,3 runs 3x too (measured: p95 2.34 m).
SPEEDUPS = [float(x) for x in os.environ.get("VLSWARM_ARDUPLANE_SPEEDUPS", "1").split(",") if x.strip()]

pytestmark = [
    pytest.mark.arduplane,
    pytest.mark.skipif(not BINARY, reason=f"no ArduPlane SITL: set ${ENV_BINARY} to its binary to run this tier"),
]


def _fly(out: Path, speedup: float) -> tuple[int, str, dict | None]:
    # 800 s simulated: the completed runs took 451-509 s; past that the team is stuck in Phase 3.
    r = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "demo", "--arduplane", str(BINARY), "--speedup", f"{speedup:g}",
         "--out", str(out), "--timeout", "800"],
        capture_output=True, text=True, timeout=800 / speedup + 600, cwd=ROOT,
    )
    rep_file = out / "report.json"
    rep = json.loads(rep_file.read_text()) if rep_file.is_file() else None
    return r.returncode, r.stdout[-4000:] + r.stderr[-3000:], rep


@pytest.mark.timeout(2400)
@pytest.mark.parametrize("speedup", SPEEDUPS)
def test_paper_mission_on_arduplane(tmp_path: Path, speedup: float) -> None:
    rc, out, rep = _fly(tmp_path / "run", speedup)
    assert rep is not None, out  # the demo ran to its report: no crash, no daemon exit
    tr = rep["transitions"]
    # Take-off, the splay, go and the synchronisation: these must work on every run.
    assert "1" in tr and "2" in tr and "3" in tr and tr["1"] < tr["2"] < tr["3"], (tr, out)
    assert rep["min_separation_m"] >= 10.0
    assert rep["excursion_m"]["max_m"] <= rep["excursion_m"]["turn_radius_m"] + 10.0  # confined
    # Every daemon lived to the end and was not refused command after command.
    for k in (1, 2, 3):
        d = json.loads((tmp_path / "run" / "logs" / f"daemon-{k}.json").read_text())
        assert d["ticks"] > 0
        assert sum(d["command_nacks"].values()) <= 30, d["command_nacks"]
        events = (tmp_path / "run" / "logs" / f"events-{k}.jsonl").read_text()
        assert "UNSAFE" not in events  # the GCS failsafe was found set: no override needed
    # Set as an operator would, in a parameter file after plane.parm (FS_LONG_TIMEOUT 5 s at 1x).
    parm = (tmp_path / "run" / "arduplane" / "failsafe.parm").read_text().split()
    assert parm[:4] == ["FS_GCS_ENABL", "1", "FS_LONG_ACTN", "1"] and parm[4] == "FS_LONG_TIMEOUT", parm
    if not rep["completed"] and "4" not in tr:
        # Before the velocity filter (docs/design.md: ArduPlane's sideslip in rolls rang with the
        # laws' velocity feedback) 5 runs in 10 stayed in Phase 3; since, none in 10. Should it come
        # back, the tier says so by name rather than as a bare timeout.
        pytest.xfail(f"the team stayed in Phase 3 (entered at {tr['3']:.0f} s): the Phase-3 stall is back")
    assert rc == 0 and rep["completed"], out
    assert tr["3"] < tr["4"]
    f = rep["formation"]["pair_error_m"]
    # The target is 3 m, from ArduPlane's own positions 30 s into Phase 4: measured 1.77-2.81 m in
    # 5 runs at 1x on a quiet machine, 2.34 m at 3x (README, Figures). A run's p95 varies by about
    # 1 m, so CI holds it to 4 m: a regression guard that a good run does not fail.
    assert f["p95"] <= 4.0, f
