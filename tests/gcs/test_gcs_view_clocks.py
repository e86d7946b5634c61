"""SwarmView with agents whose clocks differ: fed fake samples, on a fake wall clock."""

from __future__ import annotations

import pytest
from support import FakePayload, FakeSample

from gcs.view import SwarmView
from protocol import AgentState
from protocol.keyspace import state_key

KEY = b"g" * 32
SW = "clk"
T0 = 1_800_000_000.0


class Wall:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def feed(view: SwarmView, sysid: int, seq: int, t: float) -> None:
    data = AgentState(sysid, seq, round(t * 1000), 0, 0, 0, 0, 0, 0, 1).encode(KEY)
    view._on_state(FakeSample(state_key(SW, sysid), FakePayload(data)))


def run(view: SwarmView, wall: Wall, offsets: dict[int, float], seconds: float, k0: int = 0,
        silent: frozenset[int] = frozenset()) -> int:
    """Every agent at 10 Hz for ``seconds`` of wall time (1x), stamps ``T0 + wall + offset``."""
    k = k0
    for k in range(k0, k0 + int(seconds * 10)):
        wall.t = 100.0 + 0.1 * k
        for sysid, off in offsets.items():
            if sysid not in silent:
                feed(view, sysid, k, T0 + wall.t + off)
    return k + 1


def test_agents_seconds_apart_are_judged_on_their_own_clocks() -> None:
    wall = Wall()
    view = SwarmView(None, SW, KEY, wall=wall)
    run(view, wall, {1: 0.0, 2: 3.0, 3: -2.5}, 3.0)
    assert view.clock_reference == 1
    assert view.clock_offset(2) == pytest.approx(3.0, abs=0.01)
    assert view.clock_offset(3) == pytest.approx(-2.5, abs=0.01)
    assert all(view.link_age(k) == pytest.approx(0.0, abs=0.01) for k in (1, 2, 3))
    assert sum(view.rejected().values()) == 0


def test_reference_replaced_when_silent_without_a_jump_in_ages() -> None:
    wall = Wall()
    view = SwarmView(None, SW, KEY, wall=wall)
    offs = {1: 0.0, 2: 3.0, 3: -2.5}
    k = run(view, wall, offs, 3.0)
    run(view, wall, offs, 4.0, k0=k, silent=frozenset({1}))  # 1 stops: after live_s, 2 or 3 leads
    ref = view.clock_reference
    assert ref in (2, 3)
    assert view.clock_offset(ref) == pytest.approx(0.0, abs=0.01)
    other = 5 - ref
    assert view.clock_offset(other) == pytest.approx(offs[other] - offs[ref], abs=0.01)
    assert view.link_age(other) == pytest.approx(0.0, abs=0.01)
    assert sum(view.rejected().values()) == 0


def test_an_odd_first_reference_is_abandoned() -> None:
    """1 is heard first, but its clock is 1000 s off (no GPS time): 2 and 3 are refused by it,
    so the view follows 2's clock instead; then only 1 is refused."""
    wall = Wall()
    view = SwarmView(None, SW, KEY, wall=wall)
    run(view, wall, {1: 1000.0, 2: 0.0, 3: 0.2}, 3.0)
    assert view.clock_reference in (2, 3)
    assert view.clock_offset(1) is None and 1 in view.clock_refused()
    assert abs(view.clock_refused()[1] - 1000.0) < 0.5
    assert abs(view.clock_offset(3) - view.clock_offset(2) - 0.2) < 0.01
    assert view.rejected()["future"] >= 15  # 1's states once the new clock is fitted (0.5 s after the switch)


def test_an_odd_reference_within_the_limit_is_still_the_one_shown_off() -> None:
    """4 is heard first and becomes the reference, but 1-3 share a clock 3 s behind it (the
    CI case: within the limit, so nobody is refused): the status offsets are taken from the
    team's median clock, so 4 reads +3 s and 1-3 read 0."""
    wall = Wall()
    view = SwarmView(None, SW, KEY, wall=wall)
    run(view, wall, {4: 3.0, 1: 0.0, 2: 0.0, 3: 0.0}, 3.0)
    assert view.clock_reference == 4
    offs = view.clock_offsets()
    assert offs[4] == pytest.approx(3.0, abs=0.01)
    assert all(offs[k] == pytest.approx(0.0, abs=0.01) for k in (1, 2, 3))
