"""The run directory's schema (protocol/report_schema.py) is what the writer writes and the reader reads."""

from __future__ import annotations

import csv
from pathlib import Path

from support import PAPER

from gcs.report import TICK_COLUMNS_USED
from onboard.mission import load
from protocol.report_schema import (
    GEOMETRY_KEYS,
    REPORT_JSON,
    REPORT_KEYS,
    TICK_COLUMNS,
    TICKS_CSV,
    TRUTH_COLUMNS,
    TRUTH_CSV,
)
from sitl.report import FlightRecord


def test_writer_follows_the_schema(tmp_path: Path) -> None:
    rep = FlightRecord(load(PAPER), 3).write(tmp_path)
    assert tuple(rep) == REPORT_KEYS
    assert tuple(rep["geometry"]) == GEOMETRY_KEYS
    assert (tmp_path / REPORT_JSON).is_file()
    for name, columns in ((TRUTH_CSV, TRUTH_COLUMNS), (TICKS_CSV, TICK_COLUMNS)):
        with (tmp_path / name).open() as f:
            assert tuple(next(csv.reader(f))) == columns


def test_reader_reads_only_written_columns() -> None:
    assert set(TICK_COLUMNS_USED) <= set(TICK_COLUMNS)
