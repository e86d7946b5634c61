"""Link faults between agents: partitions, one-way cuts and total outages, as pure data.

A :class:`LinkPlan` answers one question, :meth:`LinkPlan.blocked`: does a state sent by ``src``
at time ``t`` reach ``dst``? The lockstep simulator asks it for every delivery; the real-process
tests cut real Zenoh links with :mod:`sitl.relay` on the same schedule. Times are simulated
seconds since the start.

Command-line forms (``vl-sitl sim``), each a window ``@T1-T2``:

- ``--partition 1,2|3@100-130``: the groups do not hear each other (agents listed in no group
  form one more group together);
- ``--cut 1>3@100-130``: 1's messages do not reach 3 (3's still reach 1);
- ``--outage 100-110``: nobody hears anybody.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class Window:
    start: float
    end: float

    def __contains__(self, t: float) -> bool:
        return self.start <= t < self.end


@dataclass(frozen=True, slots=True)
class Partition:
    groups: tuple[frozenset[int], ...]
    window: Window

    def separates(self, a: int, b: int) -> bool:
        ga = next((i for i, g in enumerate(self.groups) if a in g), -1)
        gb = next((i for i, g in enumerate(self.groups) if b in g), -1)
        return ga != gb

    def __str__(self) -> str:
        return "|".join(",".join(map(str, sorted(g))) for g in self.groups) + f"@{_w(self.window)}"


@dataclass(frozen=True, slots=True)
class Cut:
    src: int
    dst: int
    window: Window

    def __str__(self) -> str:
        return f"{self.src}>{self.dst}@{_w(self.window)}"


@dataclass(frozen=True, slots=True)
class LinkPlan:
    partitions: tuple[Partition, ...] = ()
    cuts: tuple[Cut, ...] = ()
    outages: tuple[Window, ...] = ()
    _windows: tuple[Window, ...] = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ws = [p.window for p in self.partitions] + [c.window for c in self.cuts] + list(self.outages)
        object.__setattr__(self, "_windows", tuple(ws))

    def __bool__(self) -> bool:
        return bool(self._windows)

    def active(self, t: float) -> bool:
        """Whether any fault is on at ``t`` (the simulator's fast path is taken otherwise)."""
        return any(t in w for w in self._windows)

    def blocked(self, src: int, dst: int, t: float) -> bool:
        """A message from ``src`` sent at ``t`` does not reach ``dst``."""
        if any(t in w for w in self.outages):
            return True
        if any(c.src == src and c.dst == dst and t in c.window for c in self.cuts):
            return True
        return any(t in p.window and p.separates(src, dst) for p in self.partitions)

    @property
    def healed_at(self) -> float | None:
        """When the last fault ends (None without faults): what healing is measured from."""
        return max(w.end for w in self._windows) if self._windows else None

    def windows(self) -> list[dict[str, object]]:
        """Every fault window, for report.json."""
        out: list[dict[str, object]] = []
        out += [{"kind": "partition", "spec": str(p), "start": p.window.start, "end": p.window.end}
                for p in self.partitions]
        out += [{"kind": "cut", "spec": str(c), "start": c.window.start, "end": c.window.end} for c in self.cuts]
        out += [{"kind": "outage", "spec": _w(w), "start": w.start, "end": w.end} for w in self.outages]
        return out


def _w(w: Window) -> str:
    return f"{w.start:g}-{w.end:g}"


def parse_window(text: str) -> Window:
    """``T1-T2`` in seconds, T1 < T2."""
    a, sep, b = text.partition("-")
    try:
        if not sep:
            raise ValueError
        w = Window(float(a), float(b))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a window is T1-T2 in seconds") from None
    if not (0.0 <= w.start < w.end < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= T1 < T2")
    return w


def _sysid(text: str, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: {text!r} is not a system id") from None
    if not 1 <= v <= 254:
        raise argparse.ArgumentTypeError(f"{what}: system id {v} not in 1..254")
    return v


def parse_partition(text: str) -> Partition:
    """``1,2|3@T1-T2``."""
    spec, at, win = text.partition("@")
    if not at or "|" not in spec:
        raise argparse.ArgumentTypeError(f"{text!r}: a partition is GROUP|GROUP[|...]@T1-T2, e.g. 1,2|3@100-130")
    groups = tuple(frozenset(_sysid(s, text) for s in g.split(",")) for g in spec.split("|"))
    seen: set[int] = set()
    for g in groups:
        if seen & g:
            raise argparse.ArgumentTypeError(f"{text!r}: system id {min(seen & g)} in two groups")
        seen |= g
    return Partition(groups, parse_window(win))


def parse_cut(text: str) -> Cut:
    """``1>3@T1-T2``: 1's messages do not reach 3."""
    spec, at, win = text.partition("@")
    src, gt, dst = spec.partition(">")
    if not at or not gt:
        raise argparse.ArgumentTypeError(f"{text!r}: a one-way cut is SRC>DST@T1-T2, e.g. 1>3@100-130")
    c = Cut(_sysid(src, text), _sysid(dst, text), parse_window(win))
    if c.src == c.dst:
        raise argparse.ArgumentTypeError(f"{text!r}: a cut needs two different agents")
    return c


def parse_outage(text: str) -> Window:
    """``T1-T2``: every link down."""
    return parse_window(text)


def plan_sysids(plan: LinkPlan) -> set[int]:
    """Every system id a plan names (the CLI checks them against the team)."""
    ids: set[int] = set()
    for p in plan.partitions:
        for g in p.groups:
            ids |= g
    for c in plan.cuts:
        ids |= {c.src, c.dst}
    return ids
