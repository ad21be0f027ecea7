"""The one pack-trace file format of the ``hpr`` tools: CSV ``t,voltage,current`` at the sampling rate.

``hpr sim discharge --csv`` writes it and ``hpr collapse detect`` reads it (docs/models.md, the
collapse detector's input): a header line naming the columns, then one row per sample — ``t`` in
seconds, ``voltage`` the pack's terminal voltage in volts, ``current`` the pack current in amperes
(discharging positive). The sampling rate is the io_bridge's 100 Hz (Ts = 0.01 s, the detector's
window of 200 samples, thesis §4.1.4). Readers look columns up by name, in any order, and ignore
extra columns (the simulator adds ``soc``, the true state of charge). A name ending in ``.gz`` is
gzip-compressed on both sides (measured: 36 bytes a row as text, 8 gzipped; a three-hour discharge
at 100 Hz is ≈ 39 MB of text, ≈ 9 MB gzipped).
"""

from __future__ import annotations

import csv
import gzip
import io
from pathlib import Path
from typing import IO

from models.robot import CONTROL_PERIOD_S

COLUMNS = ("t", "voltage", "current")  # the canonical three: every reader needs exactly these
SAMPLE_PERIOD_S = CONTROL_PERIOD_S  # the io_bridge's 100 Hz power samples (thesis §4.1.5), the detector's Ts


def is_gzip(path: str | Path) -> bool:
    return str(path).lower().endswith(".gz")


def open_text(path: str | Path, mode: str = "r") -> IO[str]:
    """Open a trace for reading ("r") or writing ("w") as text, through gzip when the name ends in .gz."""
    if is_gzip(path):
        return io.TextIOWrapper(gzip.GzipFile(path, mode + "b"), encoding="utf-8", newline="")
    return open(path, mode, encoding="utf-8", newline="")


def time_decimals(period_s: float) -> int:
    """Decimals that print every multiple of ``period_s`` exactly (0.01 s → 2, 0.005 s → 3)."""
    for d in range(0, 10):
        if abs(round(period_s, d) - period_s) <= 1e-9 * max(period_s, 1.0):
            return d
    return 9


class TraceWriter:
    """Streams rows ``t, voltage, current[, extras…]`` to ``path`` (gzip if it ends in .gz)."""

    def __init__(self, path: str | Path, period_s: float, extra: tuple[str, ...] = ()) -> None:
        self._fh = open_text(path, "w")
        self._w = csv.writer(self._fh)
        self._w.writerow([*COLUMNS, *extra])
        self._tfmt = f"{{:.{time_decimals(period_s)}f}}"
        self.rows = 0

    def add(self, t: float, voltage: float, current: float, *extra: float) -> None:
        self._w.writerow([self._tfmt.format(t), f"{voltage:.6f}", f"{current:.6f}", *(f"{x:.6f}" for x in extra)])
        self.rows += 1

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
