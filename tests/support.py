"""Helpers shared by the test modules (on the path through pytest's `pythonpath = tests`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]  # the repository
PAPER = ROOT / "examples" / "paper.toml"  # the paper's mission (Table I, Section IV-B)


def wait_until(cond: Callable[[], bool], timeout: float, what: str, check: Callable[[], None] = lambda: None) -> None:
    """Poll ``cond`` until it holds; fail the test naming ``what`` after ``timeout`` s of wall time.
    ``check`` runs on every poll (e.g. fail at once if a process died)."""
    deadline = time.monotonic() + timeout
    while not cond():
        check()
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


@dataclass
class FakePayload:
    """A Zenoh payload as the subscriber callbacks read it."""

    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


class FakeSample:
    """A Zenoh sample as the subscriber callbacks read it: key, payload, kind."""

    def __init__(self, key_expr: str, payload: FakePayload | None, kind: object = None) -> None:
        self.key_expr = key_expr
        self.payload = payload
        self.kind = zenoh.SampleKind.PUT if kind is None else kind
