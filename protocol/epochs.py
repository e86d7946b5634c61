"""The command-epoch rule, one home for the peer link, the phase manager and the commander.

Every operator command carries an epoch; every agent state carries the epoch its agent is in.
An agent follows the highest epoch it has seen, from the operator or from an authenticated
peer's state, as if it had received that command itself, so an agent that missed a command
follows its peers (docs/design.md, "Phases"). An equal or older epoch never moves it.
"""

from __future__ import annotations

from protocol.messages import CommandCode

#: The first phase an agent enters only after a GO (Section III-A: Phase 2, the transition).
FIRST_PHASE_AFTER_GO = 2


def supersedes(seen: int, current: int) -> bool:
    """Whether an epoch ``seen`` in a command or a peer's state is to be followed from ``current``."""
    return seen > current


def command_of_phase(phase: int) -> CommandCode:
    """The command a peer's state of a newer epoch implies: in Phase 2 or beyond it followed a GO,
    below it an ABORT (which sends the team back to Phase 1)."""
    return CommandCode.GO if phase >= FIRST_PHASE_AFTER_GO else CommandCode.ABORT


def fresh_epoch(*seen: int) -> int:
    """The epoch of a new operator command: one above every epoch seen."""
    return max(seen, default=0) + 1
