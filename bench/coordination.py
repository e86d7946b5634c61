"""Benchmark of the coordination core: one agent's control step and the all-agents gradient.

    .venv/bin/python bench/coordination.py [--full-naive] [--strict]

For N = 3, 10, 100, 1000 agents in the splay (M = N, K = pattern_gains(N)) it prints the median
time of
  - one agent's control step: `law_flight` (the flight-simplified law of Section IV-B, the row
    the core asks of `accelerations(..., agents=[k], simplified=True)`) and the full law (3)
    through `accelerations(..., agents=[k])`;
  - the all-agents gradient `potential_gradient` (order parameters, O(N·M));
  - the naive double sum `potential_gradient_naive` (O(N²·M)). At N = 1000 that is 1e9 terms,
    so unless --full-naive is given it is timed on the first M' = 20 harmonics and scaled by
    M/M' (each harmonic costs the same N×N sine), and the cell is marked "~ (extrapolated)".
Then the targets (docs/design.md, "Performance targets"), measured in this same run: the
all-agents gradient at N = M = 300 at least 20x faster than the naive sum, and one agent's step
at N = 3 under 100 µs.
Timings never gate CI; --strict only turns a FAIL into exit status 1.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import timeit
from collections.abc import Callable

import numpy as np

from onboard.law.coordination import (
    PlainGains,
    accelerations,
    law_flight,
    pattern_gains,
    potential_gradient,
    potential_gradient_naive,
)

GAINS = PlainGains(K_r=0.15, K_rdot=1.0, K_rtheta=0.0, K_theta=39.0, K_thetadot=4.0, K_thetad=39.0)
R0, OMEGA0 = 60.0, 0.25
NAIVE_SAMPLE_M = 20


def median_seconds(fn: Callable[[], object], repeat: int = 7, min_batch_s: float = 0.05) -> float:
    """Median over `repeat` batches of the time per call; a batch lasts at least min_batch_s."""
    timer = timeit.Timer(fn)
    number = 1
    while True:
        if timer.timeit(number) >= min_batch_s or number >= 1_000_000:
            break
        number *= 4
    return statistics.median(t / number for t in timer.repeat(repeat=repeat, number=number))


def team(N: int, seed: int = 0):
    """N agents near the waiting circle, phases random, velocities roughly tangential."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, N)
    r = R0 + rng.normal(0, 5, N)
    X = np.stack([r * np.cos(th), r * np.sin(th)], 1)
    V = OMEGA0 * r[:, None] * np.stack([-np.sin(th), np.cos(th)], 1) + rng.normal(0, 1, (N, 2))
    return th, X, V


def fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:8.1f} µs"
    if seconds < 1.0:
        return f"{seconds * 1e3:8.2f} ms"
    return f"{seconds:8.2f} s "


def step_times(N: int) -> tuple[float, float]:
    _, X, V = team(N)
    K = pattern_gains(N)
    z = np.zeros(2)
    kw = dict(M=N, K=K, r0=R0, omega0=OMEGA0, gains=GAINS)
    flight = median_seconds(lambda: law_flight(0, X, V, z, z, z, **kw))
    full = median_seconds(lambda: accelerations(X, V, z, z, z, agents=[0], **kw))
    return flight, full


def gradient_times(N: int, full_naive: bool) -> tuple[float, float, bool]:
    """(fast, naive, extrapolated) for M = N."""
    th, _, _ = team(N)
    K = pattern_gains(N)
    fast = median_seconds(lambda: potential_gradient(th, N, K))
    if N <= 300 or full_naive:
        reps = 3 if N > 300 else 5
        naive = median_seconds(lambda: potential_gradient_naive(th, N, K), repeat=reps, min_batch_s=0.0)
        return fast, naive, False
    m = NAIVE_SAMPLE_M
    sample = median_seconds(lambda: potential_gradient_naive(th, m, K[:m]), repeat=3, min_batch_s=0.0)
    return fast, sample * N / m, True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full-naive", action="store_true", help="time the naive sum at N = 1000 in full")
    ap.add_argument("--strict", action="store_true", help="exit 1 if a target fails")
    args = ap.parse_args(argv)

    print(f"numpy {np.__version__}, Python {sys.version.split()[0]}; medians of repeated timeit batches")
    print(f"M = N, K = pattern_gains(N), r0 = {R0}, omega0 = {OMEGA0}\n")
    head = (
        f"{'N':>5} | {'one agent: law_flight':>22} | {'one agent: law (3)':>19} | "
        f"{'all-agents gradient':>20} | {'naive double sum':>24} | {'speed-up':>9}"
    )
    print(head)
    print("-" * len(head))
    for N in (3, 10, 100, 1000):
        flight, full = step_times(N)
        fast, naive, extrapolated = gradient_times(N, args.full_naive)
        naive_cell = f"~{fmt(naive)} (extrap.)" if extrapolated else f"{fmt(naive)}"
        print(
            f"{N:>5} | {fmt(flight):>22} | {fmt(full):>19} | {fmt(fast):>20} | {naive_cell:>24} | "
            f"{naive / fast:>8.0f}x"
        )
    if not args.full_naive:
        print(
            f"(extrap.: the naive sum at N = 1000 timed on its first {NAIVE_SAMPLE_M} harmonics and "
            f"scaled by M/{NAIVE_SAMPLE_M}; --full-naive measures it)"
        )

    print("\nTargets (measured in this run):")
    fast300, naive300, _ = gradient_times(300, full_naive=True)
    ratio = naive300 / fast300
    ok_grad = ratio >= 20.0
    print(
        f"  all-agents gradient at N = M = 300: {fmt(fast300).strip()} vs naive {fmt(naive300).strip()}"
        f" -> {ratio:.0f}x (target >= 20x)  {'PASS' if ok_grad else 'FAIL'}"
    )
    flight3, full3 = step_times(3)
    ok_step = flight3 < 100e-6 and full3 < 100e-6
    print(
        f"  one agent's step at N = 3: law_flight {fmt(flight3).strip()}, law (3) {fmt(full3).strip()}"
        f" (target < 100 µs)  {'PASS' if ok_step else 'FAIL'}"
    )
    return 0 if (ok_grad and ok_step) or not args.strict else 1


if __name__ == "__main__":
    raise SystemExit(main())
