"""What `vl-gcs status` says of each agent's team (gcs/teamview.py)."""

from __future__ import annotations

from gcs.teamview import team_cells, team_warnings
from protocol.messages import AgentState


def st(sysid: int, team: int, heard: int) -> AgentState:
    return AgentState(sysid, 1, 0, 0, 0, 0, 0, 0, 0, 3, 1, team=team, heard=heard)


def test_one_team_raises_nothing():
    s = {k: st(k, 0b111, 0b111) for k in (1, 2, 3)}
    assert team_warnings(s) == []
    assert team_cells(s)[2] == ("3 111", "3 111")


def test_a_partition_and_a_disagreement_are_named():
    s = {1: st(1, 0b011, 0b011), 2: st(2, 0b011, 0b011), 3: st(3, 0b111, 0b100)}
    w = team_warnings(s)
    assert w[0] == "disagreement: 1,2 fly team 11. (N=2); 3 fly team 111 (N=3)"
    assert w[1] == "partition: 1 hears 2 of 3; 2 hears 2 of 3; 3 hears 1 of 3"
    assert team_cells(s)[3] == ("3 111", "1 ..1")
