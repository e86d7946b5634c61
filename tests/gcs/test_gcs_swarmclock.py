"""SwarmClock on synthetic timestamps: offset and rate learnt, robust to jitter and replays."""

from __future__ import annotations

import random

import pytest

from gcs.swarmclock import SwarmClock


class FakeWall:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


T0 = 1_700_000_000.0  # the swarm's UNIX time when the test's wall clock reads W0
W0 = 1000.0


def truth(w: float, rate: float, offset: float = 0.0) -> float:
    return T0 + offset + rate * (w - W0)


def feed(clock: SwarmClock, wall: FakeWall, rate: float, seconds: float, *, hz: float = 30.0,
         jitter: float = 0.02, offset: float = 0.0, rng: random.Random | None = None) -> None:
    """Messages sent at ``hz`` wall, each arriving 0..jitter wall seconds late."""
    rng = rng or random.Random(1)
    sent = wall.t
    end = wall.t + seconds
    while sent < end:
        sent += 1.0 / hz
        wall.t = sent + rng.uniform(0.0, jitter)  # arrival
        clock.observe(truth(sent, rate, offset))


def test_falls_back_to_unix_time_before_any_observation() -> None:
    clock = SwarmClock(FakeWall(), fallback=lambda: 42.0)
    assert clock.now() == 42.0 and not clock.observed and not clock.synced


@pytest.mark.parametrize("rate", [1.0, 10.0])
@pytest.mark.parametrize("offset", [0.0, -3.7, 250.0])
def test_tracks_offset_and_rate_with_jitter(rate: float, offset: float) -> None:
    wall = FakeWall(W0)
    clock = SwarmClock(wall, fallback=lambda: T0)
    feed(clock, wall, rate, 6.0, offset=offset)
    assert clock.synced
    assert clock.rate == pytest.approx(rate, rel=0.02)
    rng = random.Random(7)
    for _ in range(50):  # between messages and a little beyond the last one
        wall.t += rng.uniform(0.0, 0.2)
        assert abs(clock.now() - truth(wall.t, rate, offset)) < 0.1 * rate
        feed(clock, wall, rate, 0.1, offset=offset, rng=rng)


def test_first_observation_sets_the_time_at_once() -> None:
    wall = FakeWall(W0)
    clock = SwarmClock(wall, fallback=lambda: 0.0)
    clock.observe(T0)
    assert clock.now() == pytest.approx(T0) and clock.observed and not clock.synced


def test_never_runs_behind_a_timestamp_it_has_seen() -> None:
    wall = FakeWall(W0)
    clock = SwarmClock(wall)
    feed(clock, wall, 10.0, 3.0, jitter=0.05)
    t_new = truth(wall.t, 10.0)
    clock.observe(t_new)
    assert clock.now() >= t_new - 1e-6


def test_old_observations_do_not_pull_it_back() -> None:
    wall = FakeWall(W0)
    clock = SwarmClock(wall)
    feed(clock, wall, 1.0, 3.0)
    before = clock.now()
    assert clock.observe(T0 - 600.0) is False  # a replay of something 10 minutes old
    assert clock.ignored == 1
    assert clock.now() == pytest.approx(before)


def test_a_forward_jump_restarts_the_fit() -> None:
    """Bootstrapped from an old replayed timestamp, the clock follows the genuine ones."""
    wall = FakeWall(W0)
    clock = SwarmClock(wall)
    clock.observe(T0 - 600.0)  # the first thing heard was a replay
    feed(clock, wall, 1.0, 2.0)
    assert clock.jumps == 1
    assert abs(clock.now() - truth(wall.t, 1.0)) < 0.1


def test_a_persistent_step_back_is_followed() -> None:
    wall = FakeWall(W0)
    clock = SwarmClock(wall)
    feed(clock, wall, 1.0, 2.0)
    feed(clock, wall, 1.0, 5.0, offset=-100.0)  # e.g. the SITL restarted with an older time
    assert abs(clock.now() - truth(wall.t, 1.0, -100.0)) < 0.1


def test_a_change_of_speedup_is_followed() -> None:
    wall = FakeWall(W0)
    clock = SwarmClock(wall)
    feed(clock, wall, 1.0, 3.0)
    # From now on the swarm runs 10x: continuous in time, steeper.
    w_switch, t_switch = wall.t, truth(wall.t, 1.0)
    rng = random.Random(3)
    sent = wall.t
    while sent < w_switch + 8.0:
        sent += 1 / 30
        wall.t = sent + rng.uniform(0, 0.02)
        clock.observe(t_switch + 10.0 * (sent - w_switch))
    assert clock.rate == pytest.approx(10.0, rel=0.02)
    assert abs(clock.now() - (t_switch + 10.0 * (wall.t - w_switch))) < 1.0
