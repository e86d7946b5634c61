"""When an agent is ready for the operator's ``go``: the one rule of ``vl-gcs go``, the lockstep
simulator and the demo.

Ready means Phase 1 with READY set (the phase manager's criteria held for the dwell time) and
nothing that contradicts it: no HOLD flag and, when the agent's status was heard, GUIDED with
live telemetry. Only what an agent publishes is read, so that the GCS decides on what it hears.
"""

from __future__ import annotations

from typing import Final

from protocol.ardupilot import PlaneMode
from protocol.flags import Flag, condition_bits
from protocol.messages import MODE_UNKNOWN, Health

#: ArduPlane custom_mode numbers by name, as the operator is shown them.
MODES: Final[dict[int, str]] = {int(m): m.name for m in PlaneMode if m != PlaneMode.INITIALISING}


def mode_name(mode: int | None) -> str:
    """ArduPlane mode name, the number if unknown, "?" if not reported."""
    if mode is None or mode == MODE_UNKNOWN:
        return "?"
    return MODES.get(mode, str(mode))


def not_ready_reason(phase: int, flags: int, mode: int | None = None, health: int | None = None) -> str | None:
    """Why an agent in ``phase`` publishing ``flags`` is not ready for ``go`` (None: ready).

    ``mode`` and ``health`` are those of its last status, None when none was heard.
    """
    bits = condition_bits(flags)
    if health is not None and Health(health) & Health.DUPLICATE:  # whatever the phase: shown first
        return "DUPLICATE sysid: another vl-onboard publishes it"
    if phase == 0:
        return "phase 0: taking off"
    if phase >= 2:
        return f"phase {phase}: already past the waiting phase"
    if Flag.HOLD in bits or (mode is not None and mode != MODE_UNKNOWN and mode != PlaneMode.GUIDED):
        holding = ", daemon holding" if Flag.HOLD in bits else ""
        return f"not in GUIDED (mode {mode_name(mode)}{holding})"
    if health is not None and not Health(health) & Health.TELEMETRY:
        return "telemetry lost"
    if Flag.ON_CIRCLE not in bits:
        return "not on the circle"
    if Flag.PATTERN not in bits:
        return "not in the splay pattern yet"
    if Flag.READY not in bits:
        return "settling (criteria must hold for the dwell time)"
    return None


def ready_for_go(phase: int, flags: int, mode: int | None = None, health: int | None = None) -> bool:
    """Whether :func:`not_ready_reason` finds nothing."""
    return not_ready_reason(phase, flags, mode, health) is None
