"""One log line per reason per period, with the count of the lines held back (pure).

Receivers log what they drop; a keyless peer on the network can make them drop hundreds of
thousands of payloads a second, and one line (or one traceback) each filled a daemon's log
with thousands of lines a minute and cost it the CPU the loop needed. The caller passes the
time (seconds of any monotonic clock) and logs when told to; reasons should be a small fixed
set (never a key or a payload: those are the attacker's to vary).
"""

from __future__ import annotations

from typing import Final

DEFAULT_EVERY_S: Final[float] = 5.0
#: Reasons remembered; past this, further reasons share one slot (a caller bug, not a leak).
MAX_REASONS: Final[int] = 64
_OTHER: Final[str] = "(other reasons)"


class LogLimiter:
    """Per reason: the first line, then at most one every ``every_s``, counting the rest."""

    __slots__ = ("_held", "_last", "_total", "every_s")

    def __init__(self, every_s: float = DEFAULT_EVERY_S) -> None:
        if not every_s > 0:
            raise ValueError(f"every_s must be > 0, got {every_s!r}")
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._total: dict[str, int] = {}

    def admit(self, reason: str, now: float) -> int | None:
        """None: hold this line back (counted). Else log it now: the number held back since
        the last line of ``reason`` is returned, for the line to say so."""
        if reason not in self._last and len(self._last) >= MAX_REASONS:
            reason = _OTHER
        self._total[reason] = self._total.get(reason, 0) + 1
        last = self._last.get(reason)
        if last is not None and now - last < self.every_s:
            self._held[reason] = self._held.get(reason, 0) + 1
            return None
        self._last[reason] = now
        return self._held.pop(reason, 0)

    def held(self, reason: str) -> int:
        """Lines of ``reason`` held back since its last admitted one."""
        return self._held.get(reason, 0)

    def total(self, reason: str) -> int:
        """Every line of ``reason`` asked for, admitted or not."""
        return self._total.get(reason, 0)


def suffix(held: int) -> str:
    """What an admitted line adds about those held back ("" when none were)."""
    return f" ({held} more since the last such line)" if held else ""
