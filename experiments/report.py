"""What the experiments write besides plots: CSV files, Markdown tables and strict JSON."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np


def fmt(v) -> str:
    """A number to 4 significant digits (∞ for infinity); anything else as text."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)
    if math.isinf(v):
        return "∞"
    return f"{v:.4g}"


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence]) -> None:
    """One CSV file; numbers to 6 significant digits, text as is."""
    with path.open("w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(header)
        for row in rows:
            wr.writerow([f"{v:.6g}" if isinstance(v, (float, np.floating, int, np.integer))
                         and not isinstance(v, bool) else v for v in row])


def md_table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """A Markdown table (cells already text, or formatted by :func:`fmt`)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def text_table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """An aligned plain-text table for the terminal (cells text, or formatted by :func:`fmt`); numbers right-aligned."""
    cells = [[c if isinstance(c, str) else fmt(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[j]) for r in cells)) if cells else len(h) for j, h in enumerate(header)]

    def line(row: Sequence[str], first_left: bool = True) -> str:
        return "  ".join(c.ljust(w) if j == 0 and first_left else c.rjust(w)
                         for j, (c, w) in enumerate(zip(row, widths, strict=True)))

    return "\n".join([line(header), "  ".join("-" * w for w in widths), *(line(r) for r in cells)])


def metrics_table(rows: dict[str, dict[str, float]], keys: list[str], first: str = "controller") -> str:
    """Markdown table of named metric dicts: one row per name, one column per key."""
    return md_table([first, *keys], [[name, *(m.get(k, float("nan")) for k in keys)] for name, m in rows.items()])


def metrics_csv(path: Path, groups: dict[str, dict[str, dict[str, float]]]) -> None:
    """All metrics of several experiments in one long CSV (experiment, controller, metric columns)."""
    keys = sorted({k for g in groups.values() for m in g.values() for k in m})
    with path.open("w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["experiment", "controller", *keys])
        for gname, g in groups.items():
            for cname, m in g.items():
                wr.writerow([gname, cname, *[m.get(k, "") for k in keys]])


def json_safe(x):
    """inf/nan → None (strict JSON), numpy scalars → Python."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def summary_text(res: dict) -> str:
    """A result dict as aligned text lines (what the experiments print without --json)."""
    lines = []
    for k, v in res.items():
        if isinstance(v, dict) and all(isinstance(x, dict) for x in v.values()):
            for c, m in v.items():
                lines.append(f"{k:12s} {c:28s} " + " ".join(f"{kk}={fmt(vv)}" for kk, vv in m.items()
                                                              if not isinstance(vv, (list, dict))))
        else:
            lines.append(f"{k:12s} {v}")
    return "\n".join(lines)
