"""protocol.readiness: the one rule for `go`, as vl-gcs, the simulator and the demo apply it."""

from __future__ import annotations

import pytest

from protocol.ardupilot import PlaneMode
from protocol.flags import Flag
from protocol.messages import MODE_UNKNOWN, Health
from protocol.readiness import mode_name, not_ready_reason, ready_for_go

READY = int(Flag.ON_CIRCLE | Flag.PATTERN | Flag.READY)


@pytest.mark.parametrize(("phase", "flags", "mode", "health", "reason"), [
    (0, READY, None, None, "phase 0: taking off"),
    (2, READY, None, None, "phase 2: already past the waiting phase"),
    (1, READY | Flag.HOLD, None, None, "not in GUIDED (mode ?, daemon holding)"),
    (1, READY, PlaneMode.LOITER, None, "not in GUIDED (mode LOITER)"),
    (1, READY, PlaneMode.GUIDED, 0, "telemetry lost"),
    (1, int(Flag.PATTERN | Flag.READY), None, None, "not on the circle"),
    (1, int(Flag.ON_CIRCLE | Flag.READY), None, None, "not in the splay pattern yet"),
    (1, int(Flag.ON_CIRCLE | Flag.PATTERN), None, None, "settling (criteria must hold for the dwell time)"),
    # Two daemons publish one sysid: shown whatever the phase, before any other reason.
    (1, READY, PlaneMode.GUIDED, int(Health.TELEMETRY | Health.DUPLICATE),
     "DUPLICATE sysid: another vl-onboard publishes it"),
    (3, READY, PlaneMode.GUIDED, int(Health.DUPLICATE), "DUPLICATE sysid: another vl-onboard publishes it"),
])  # fmt: skip
def test_reasons(phase: int, flags: int, mode: int | None, health: int | None, reason: str) -> None:
    assert not_ready_reason(phase, flags, mode, health) == reason
    assert not ready_for_go(phase, flags, mode, health)


def test_ready_with_or_without_a_status() -> None:
    assert ready_for_go(1, READY)
    assert ready_for_go(1, READY | (3 << 8), PlaneMode.GUIDED, int(Health.TELEMETRY))  # waypoint bits ignored
    assert ready_for_go(1, READY, MODE_UNKNOWN, int(Health.TELEMETRY))


def test_mode_names() -> None:
    assert (mode_name(None), mode_name(MODE_UNKNOWN), mode_name(15), mode_name(99)) == ("?", "?", "GUIDED", "99")
