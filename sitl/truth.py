"""Ground-truth record of every vehicle: the simulator's true positions at 10 Hz.

This is the record that formation precision is judged from (``truth.csv``, columns
``t,sysid,lat,lon,alt_m``; ``t`` in simulated seconds since the start). It records what
the aircraft really did, not what it reported (no GPS noise, no glitch).
"""

from __future__ import annotations

import csv
from pathlib import Path

from protocol.report_schema import TRUTH_COLUMNS

TRUTH_PERIOD = 0.1  # s: 10 Hz
COLUMNS = TRUTH_COLUMNS


class TruthRecorder:
    """Accumulates (t, sysid, lat, lon, alt_m) rows; :meth:`write_csv` writes them."""

    def __init__(self, period: float = TRUTH_PERIOD) -> None:
        self.period = period
        self.rows: list[tuple[float, int, float, float, float]] = []
        self.next_t = 0.0

    def record(self, t: float, sysid: int, lat: float, lon: float, alt_m: float) -> None:
        """Add one sample."""
        self.rows.append((t, sysid, lat, lon, alt_m))

    def write_csv(self, path: str | Path) -> Path:
        """Write the record (sorted by time then sysid) and return the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            for t, sid, lat, lon, alt in sorted(self.rows, key=lambda r: (r[0], r[1])):
                w.writerow((f"{t:.2f}", sid, f"{lat:.8f}", f"{lon:.8f}", f"{alt:.2f}"))
        return p
