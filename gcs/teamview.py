"""The team as each agent sees it, for the operator (pure: from the agents' last states).

Every state carries the sender's agreed team and the peers it hears as masks over the
mission's ``team.sysids`` (bit i for the i-th; onboard/agent/membership.py). The GCS does not read the
mission, so it shows the masks as bit strings in that order (``111``: all three) with their
counts, and says when the agents disagree on the team or some do not hear all the others.
"""

from __future__ import annotations

from collections.abc import Mapping

from protocol.messages import AgentState


def bits(mask: int, width: int) -> str:
    """``mask`` as team.sysids order reads it, first sysid first."""
    return "".join("1" if mask >> i & 1 else "." for i in range(width))


def width_of(states: Mapping[int, AgentState]) -> int:
    top = max((s.team | s.heard for s in states.values()), default=0)
    return max(top.bit_length(), len(states), 1)


def team_cells(states: Mapping[int, AgentState]) -> dict[int, tuple[str, str]]:
    """Per sysid: (its team, N), (whom it hears, how many)."""
    w = width_of(states)
    return {k: (f"{bin(s.team).count('1')} {bits(s.team, w)}", f"{bin(s.heard).count('1')} {bits(s.heard, w)}")
            for k, s in states.items()}


def team_warnings(states: Mapping[int, AgentState]) -> list[str]:
    """Disagreements (agents flying different teams) and partitions (agents not hearing all)."""
    if not states:
        return []
    w = width_of(states)
    out = []
    by_team: dict[int, list[int]] = {}
    for k, s in sorted(states.items()):
        by_team.setdefault(s.team, []).append(k)
    if len(by_team) > 1:
        out.append("disagreement: " + "; ".join(
            f"{','.join(map(str, ks))} fly team {bits(m, w)} (N={bin(m).count('1')})" for m, ks in by_team.items()))
    n = len(states)
    deaf = [f"{k} hears {bin(s.heard).count('1')} of {n}" for k, s in sorted(states.items())
            if bin(s.heard).count("1") < n]
    if deaf:
        out.append("partition: " + "; ".join(deaf))
    return out
