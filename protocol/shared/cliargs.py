"""Command-line conventions shared by ``vl-onboard``, ``vl-gcs`` and ``vl-sitl``.

Here because :mod:`protocol` is the one package all three may import: a flag error is one
line naming the flag, exit status 2, never a traceback; sysids and durations are checked the
same way everywhere.
"""

from __future__ import annotations

import argparse
import math
from typing import NoReturn

EXIT_USAGE = 2


class OneLineParser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def sysid(text: str) -> int:
    """A MAVLink system id, 1..255, in ASCII digits (``int`` would read '٢' as 2)."""
    if not (text.isascii() and text.strip().isdigit()):
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}")
    v = int(text)
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"must be in 1..255, got {v}")
    return v


def positive(text: str) -> float:
    """A finite number > 0 (seconds, a speedup...)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return v
