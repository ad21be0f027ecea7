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


def text_table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """An aligned plain-text table: the first column left-aligned, the others right-aligned, columns
    two spaces apart, a rule under the header (what the experiments print on a terminal)."""
    cells = [[str(h) for h in header]] + [[c if isinstance(c, str) else ("–" if c is None else fmt(c)) for c in row]
                                         for row in rows]
    widths = [max(len(r[j]) for r in cells) for j in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True)))

    return "\n".join([line(cells[0]), "  ".join("-" * w for w in widths)] + [line(r) for r in cells[1:]])


def _scalar(v) -> bool:
    return not isinstance(v, (dict, list, tuple))


def _group_table(title: str, group: dict[str, dict]) -> str:
    """One table of named metric dicts; metrics as rows when there are more metrics than names."""
    names = list(group)
    keys = list(dict.fromkeys(k for m in group.values() for k, v in m.items() if _scalar(v)))
    if len(keys) > len(names):
        body = text_table([title, *names], [[k, *(group[n].get(k, "") for n in names)] for k in keys])
    else:
        body = text_table([title, *keys], [[n, *(group[n].get(k, "") for k in keys)] for n in names])
    return body


def summary_text(res: dict) -> str:
    """A result dict as aligned tables (what the experiments print without --json): each group of
    named metric dicts (``{"gpc": {...}, "pi_cc": {...}}``) one table, runs of top-level metric dicts
    one table, the remaining scalars ``key: value`` lines first."""
    scalars = [f"{k}: {fmt(v)}" for k, v in res.items() if _scalar(v)]
    blocks: list[str] = ["\n".join(scalars)] if scalars else []
    run: dict[str, dict] = {}
    for k, v in res.items():
        if isinstance(v, dict) and v and all(_scalar(x) for x in v.values()):
            run[k] = v
            continue
        if run:
            blocks.append(_group_table("", run))
            run = {}
        if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
            blocks.append(f"{k}\n" + _group_table("", v))
    if run:
        blocks.append(_group_table("", run))
    return "\n\n".join(blocks)
