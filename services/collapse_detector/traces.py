"""Trace readers for ``hpr collapse detect``: CSV (t, voltage, current) and recorder MCAP files.

CSV: the tools' one trace format (common/traces.py, what ``hpr sim discharge --csv`` writes):
header ``t,voltage,current`` (any column order, extra columns such as ``soc`` ignored), seconds,
volts, amperes discharging positive, sampled at 100 Hz (Ts = 0.01 s, ±10 % per interval); a name
ending in ``.gz`` is read through gzip. Every problem is a :class:`TraceError` with one line naming
the file and line.

MCAP (the recorder's format): channel topic = Zenoh key, message encoding json, payload = the
PowerSample JSON; the pack's voltage and current are taken from ``<pack>.voltage/current`` and
the time from the message ``stamp`` (ns). Unfinished recordings (no summary/footer) are read with
the non-seeking sequential reader.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import IO

import numpy as np

from common import keys
from common.messages import PowerSample
from common.traces import COLUMNS, SAMPLE_PERIOD_S, open_text

REQUIRED = COLUMNS
TS = SAMPLE_PERIOD_S
TS_TOL = 0.1  # relative tolerance on each sample interval


class TraceError(Exception):
    """A trace that cannot be used; the message is one line naming the file and line."""


def read_csv(path: Path, ts: float = TS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fast path: numpy's C parser and vectorised checks; any problem → the line-by-line reader names the line."""
    try:
        with open_text(path) as fh:
            header = fh.readline()
            names = [h.strip().lower() for h in header.strip().split(",")]
            if all(c in names for c in REQUIRED):
                cols = [names.index(c) for c in REQUIRED]
                a = np.loadtxt(fh, delimiter=",", usecols=cols, ndmin=2, dtype=np.float64)
                if len(a) and np.isfinite(a).all():
                    d = np.diff(a[:, 0])
                    if ((d > 0) & (np.abs(d - ts) <= TS_TOL * ts)).all():
                        return a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy()
    except (OSError, ValueError, UnicodeDecodeError, EOFError):  # gzip.BadGzipFile is an OSError
        pass
    return _read_csv_checked(path, ts)


def _read_csv_checked(path: Path, ts: float = TS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        fh = open_text(path)  # noqa: SIM115
    except OSError as exc:
        raise TraceError(f"{path}: cannot open ({exc.strerror})") from None
    try:
        return _parse_csv(path, fh, ts)
    except (OSError, EOFError, UnicodeDecodeError) as exc:  # a damaged gzip stream or binary junk
        raise TraceError(f"{path}: not a readable CSV trace ({type(exc).__name__})") from None
    finally:
        fh.close()


def _parse_csv(path: Path, fh: IO[str], ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    reader = csv.reader(fh)
    header = next(reader, None)
    if header is None:
        raise TraceError(f"{path}:1: empty file (expected header t,voltage,current)")
    names = [h.strip().lower() for h in header]
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        raise TraceError(f"{path}:1: missing column(s) {', '.join(missing)} (header {','.join(header)})")
    cols = [names.index(c) for c in REQUIRED]
    rows: list[tuple[float, float, float]] = []
    prev_t = None
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            vals = tuple(float(row[c]) for c in cols)
        except (ValueError, IndexError):
            raise TraceError(f"{path}:{lineno}: non-numeric or missing value in {','.join(row)[:80]!r}") from None
        if not all(math.isfinite(x) for x in vals):
            raise TraceError(f"{path}:{lineno}: non-finite value")
        t = vals[0]
        if prev_t is not None:
            d = t - prev_t
            if d <= 0:
                raise TraceError(f"{path}:{lineno}: time not increasing ({prev_t:g} → {t:g})")
            if abs(d - ts) > TS_TOL * ts:
                raise TraceError(f"{path}:{lineno}: sample interval {d:g} s, expected {ts:g} s (100 Hz)")
        prev_t = t
        rows.append(vals)
    if not rows:
        raise TraceError(f"{path}:2: no samples")
    a = np.asarray(rows)
    return a[:, 0], a[:, 1], a[:, 2]


def read_mcap(path: Path, pack: str, robot: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from mcap.reader import NonSeekingReader, make_reader

    if pack not in ("battery1", "battery2"):
        raise TraceError(f"{path}: --pack must be battery1 or battery2 (got {pack!r})")
    suffix = "/" + keys.POWER.suffix
    t: list[float] = []
    v: list[float] = []
    i: list[float] = []
    rejected = 0

    def consume(reader) -> None:
        nonlocal rejected
        # file order (log_time_order=False): a sorted read would buffer everything and lose it all
        # at a truncated tail; the samples are sorted by stamp afterwards anyway
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            if not topic.endswith(suffix) or (robot is not None and topic != keys.POWER.key(robot)):
                continue
            try:
                msg = PowerSample.model_validate(json.loads(message.data))
            except Exception:  # noqa: BLE001 - malformed samples are counted, never fatal
                rejected += 1
                continue
            src = getattr(msg, pack)
            t.append(msg.stamp * 1e-9)
            v.append(src.voltage)
            i.append(src.current)

    try:
        with open(path, "rb") as fh:
            try:
                consume(make_reader(fh))
            except Exception:  # noqa: BLE001 - unfinished file (no summary): read it sequentially
                t.clear(), v.clear(), i.clear()
                fh.seek(0)
                try:
                    consume(NonSeekingReader(fh))
                except Exception as exc:  # noqa: BLE001 - a truncated tail ends the sequential read
                    if not t:
                        raise TraceError(f"{path}: not a readable MCAP file ({type(exc).__name__})") from None
    except OSError as exc:
        raise TraceError(f"{path}: cannot open ({exc.strerror})") from None
    if not t:
        raise TraceError(f"{path}: no {keys.POWER.suffix} messages")
    ta = np.asarray(t)
    order = np.argsort(ta, kind="stable")
    return ta[order], np.asarray(v)[order], np.asarray(i)[order]


def read_trace(path: Path, pack: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if path.suffix.lower() == ".mcap":
        return read_mcap(path, pack or "battery1")
    return read_csv(path)


def read_true_soc(path: Path, n: int) -> np.ndarray | None:
    """The true SOC per sample of a CSV trace with a ``soc`` column (`hpr sim discharge --csv` writes it),
    None when the file has none (a recording, a measured trace) or its length differs from ``n``."""
    if path.suffix.lower() == ".mcap":
        return None
    try:
        with open_text(path) as fh:
            names = [h.strip().lower() for h in fh.readline().strip().split(",")]
            if "soc" not in names:
                return None
            soc = np.loadtxt(fh, delimiter=",", usecols=[names.index("soc")], ndmin=1, dtype=np.float64)
    except (OSError, ValueError, UnicodeDecodeError, EOFError):
        return None
    return soc if len(soc) == n and np.isfinite(soc).all() else None
