"""Load-current profiles for discharges: constant, square, sine, triangle (thesis §4.1) and CSV.

Spec strings (``hpr sim discharge --load …``):

- ``constant:A`` — A amperes.
- ``square:A,F``, ``sine:A,F``, ``triangle:A,F`` — a periodic current of mean A and frequency F Hz
  swinging between 0 and 2·A: i(t) = A·(1 + w(F·t)) with w the unit square/sine/triangle wave
  (w(0) = 0 for sine and triangle, +1 for square), so every shape removes charge at the same mean
  rate as ``constant:A`` (the thesis grid's "1…10 A"). An optional third value sets the swing:
  ``sine:A,F,S`` gives A + S·w (S ≤ A keeps the current ≥ 0).
- ``csv:FILE`` — a two-column CSV (t [s], current [A]) with a header line, or a trace of the tools'
  format (columns ``t`` and ``current`` by name, common/traces.py; ``.gz`` read through gzip), held
  (zero-order) between samples and repeated with its own period after its last sample.

Stepped at Δ the current of each step is its average over the step (``profile.samples(n, dt)``),
so the charge is exact whatever the frequency; ``current(t)`` is the instantaneous value.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.traces import open_text

SHAPES = ("constant", "square", "sine", "triangle", "csv")


class LoadError(ValueError):
    """Malformed load spec or CSV (one line naming the spec/file and the problem)."""


@dataclass(frozen=True)
class LoadProfile:
    shape: str
    mean_a: float = 0.0
    freq_hz: float = 0.0
    swing_a: float = 0.0
    table_t: tuple[float, ...] = ()
    table_i: tuple[float, ...] = ()
    name: str = ""

    def current(self, t: float) -> float:
        s = self.shape
        if s == "constant":
            return self.mean_a
        if s == "csv":
            return float(self.samples_at(np.array([t]))[0])
        ph = (self.freq_hz * t) % 1.0
        if s == "sine":
            w = math.sin(2.0 * math.pi * ph)
        elif s == "square":
            w = 1.0 if ph < 0.5 else -1.0
        else:  # triangle: 0 → +1 at ¼ → −1 at ¾ → 0
            w = 4.0 * ph if ph < 0.25 else 2.0 - 4.0 * ph if ph < 0.75 else 4.0 * ph - 4.0
        return self.mean_a + self.swing_a * w

    def samples_at(self, t: np.ndarray) -> np.ndarray:
        """Vectorised current at times ``t``."""
        s = self.shape
        if s == "constant":
            return np.full(t.shape, self.mean_a)
        if s == "csv":
            tt = np.asarray(self.table_t)
            period = tt[-1] - tt[0] if len(tt) > 1 else 1.0
            tq = tt[0] + np.mod(t - tt[0], period) if period > 0 else np.full(t.shape, tt[0])
            idx = np.clip(np.searchsorted(tt, tq, side="right") - 1, 0, len(tt) - 1)
            return np.asarray(self.table_i)[idx]
        ph = np.mod(self.freq_hz * t, 1.0)
        if s == "sine":
            w = np.sin(2.0 * np.pi * ph)
        elif s == "square":
            w = np.where(ph < 0.5, 1.0, -1.0)
        else:
            w = np.where(ph < 0.25, 4.0 * ph, np.where(ph < 0.75, 2.0 - 4.0 * ph, 4.0 * ph - 4.0))
        return self.mean_a + self.swing_a * w

    def samples(self, n: int, dt: float, start: int = 0) -> np.ndarray:
        """Step-average currents of steps start … start + n − 1 (exact charge per step).

        For the periodic shapes the average over [t, t + Δ] is A + S·(W(F·(t+Δ)) − W(F·t))/(F·Δ) with W
        the antiderivative of the unit wave over one period (zero at whole periods). When a whole
        number of periods fits in Δ (100 Hz and 1000 Hz at Δ = 0.01 s) the step average is the mean:
        a model stepped at Δ cannot see faster ripple, and sampling the wave instead would alias it.
        """
        k = np.arange(start, start + n, dtype=np.float64)
        if self.shape in ("constant", "csv"):
            return self.samples_at(k * dt)
        f = self.freq_hz
        w0 = _antiderivative(self.shape, np.mod(f * k * dt, 1.0))
        w1 = _antiderivative(self.shape, np.mod(f * (k + 1.0) * dt, 1.0))
        return self.mean_a + self.swing_a * (w1 - w0) / (f * dt)


def _antiderivative(shape: str, ph: np.ndarray) -> np.ndarray:
    """W(φ) = ∫₀^φ w(s) ds for the unit wave over one period (W(0) = W(1) = 0)."""
    if shape == "sine":
        return (1.0 - np.cos(2.0 * np.pi * ph)) / (2.0 * np.pi)
    if shape == "square":
        return np.where(ph < 0.5, ph, 1.0 - ph)
    return np.where(ph < 0.25, 2.0 * ph * ph,
                    np.where(ph < 0.75, 2.0 * ph - 2.0 * ph * ph - 0.25, 2.0 * (1.0 - ph) ** 2))


def parse_load(spec: str) -> LoadProfile:
    shape, _, rest = spec.strip().partition(":")
    if shape not in SHAPES:
        raise LoadError(f"--load {spec!r}: unknown shape {shape!r} (one of {', '.join(SHAPES)})")
    if shape == "csv":
        return _load_csv(spec, rest)
    try:
        values = [float(v) for v in rest.split(",")] if rest else []
    except ValueError:
        raise LoadError(f"--load {spec!r}: values must be numbers") from None
    if any(not math.isfinite(v) for v in values):
        raise LoadError(f"--load {spec!r}: values must be finite")
    if shape == "constant":
        if len(values) != 1:
            raise LoadError(f"--load {spec!r}: expected constant:AMPS")
        return LoadProfile("constant", values[0], name=spec)
    if len(values) not in (2, 3):
        raise LoadError(f"--load {spec!r}: expected {shape}:MEAN_A,FREQ_HZ[,SWING_A]")
    mean, freq = values[0], values[1]
    swing = values[2] if len(values) == 3 else mean
    if freq <= 0:
        raise LoadError(f"--load {spec!r}: frequency must be > 0")
    return LoadProfile(shape, mean, freq, swing, name=spec)


def _load_csv(spec: str, path_s: str) -> LoadProfile:
    path = Path(path_s)
    try:
        with open_text(path) as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise LoadError(f"--load {spec!r}: {path}: no such file") from None
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise LoadError(f"--load {spec!r}: {path}: {getattr(exc, 'strerror', None) or 'unreadable'}") from None
    t: list[float] = []
    i: list[float] = []
    names = [c.strip().lower() for c in rows[0]] if rows else []
    # a trace of the tools' format (common/traces.py) by its column names; otherwise (t, current) positionally
    ct, ci = (names.index("t"), names.index("current")) if {"t", "current"} <= set(names) else (0, 1)
    for n, row in enumerate(rows, start=1):
        if not row or not "".join(row).strip():
            continue
        try:
            tv, iv = float(row[ct]), float(row[ci])
        except (ValueError, IndexError):
            if n == 1:
                continue  # header
            raise LoadError(f"{path}:{n}: expected 't,current' numbers, got {','.join(row)!r}") from None
        if not (math.isfinite(tv) and math.isfinite(iv)):
            raise LoadError(f"{path}:{n}: non-finite value")
        if t and tv <= t[-1]:
            raise LoadError(f"{path}:{n}: time {tv} is not increasing")
        t.append(tv)
        i.append(iv)
    if not t:
        raise LoadError(f"{path}: no samples")
    return LoadProfile("csv", table_t=tuple(t), table_i=tuple(i), name=spec)


def thesis_grid() -> list[LoadProfile]:
    """Thesis §4.1 / Table 8 training grid: 4 shapes × 1…10 A × 6 frequencies = 240 profiles.

    The constant profile has no frequency; it is repeated for each of the 6 frequencies, as in the
    thesis's 4 × 10 × 6 count (the 60 constant discharges are 10 distinct ones, 6 times each).
    """
    out = []
    for shape in ("constant", "square", "sine", "triangle"):
        for amps in range(1, 11):
            for f in (0.01, 0.1, 1.0, 10.0, 100.0, 1000.0):
                spec = f"constant:{amps}" if shape == "constant" else f"{shape}:{amps},{f:g}"
                out.append(parse_load(spec))
    return out


class GridSampler:
    """Step-average currents [P, n] of many profiles at once (the same values as ``LoadProfile.samples``).

    A periodic profile whose period is a whole number of steps (every thesis-grid frequency at
    Δ = 0.01 s: 10000, 1000, 100, 10, 1 and 0.1 steps) repeats its step averages exactly, so one
    period is computed once and tiled by index; other profiles are evaluated directly.
    """

    def __init__(self, profiles: list[LoadProfile], dt: float) -> None:
        self.profiles = profiles
        self.dt = dt
        self.groups: dict[int, tuple[list[int], np.ndarray]] = {}
        self.direct: list[int] = []
        by_period: dict[int, list[int]] = {}
        for j, p in enumerate(profiles):
            period = _period_steps(p, dt)
            if period is None:
                self.direct.append(j)
            else:
                by_period.setdefault(period, []).append(j)
        for period, rows in by_period.items():
            table = np.stack([profiles[j].samples(period, dt) for j in rows])
            self.groups[period] = (rows, table)

    def __call__(self, start: int, n: int) -> np.ndarray:
        out = np.empty((len(self.profiles), n))
        for period, (rows, table) in self.groups.items():
            idx = np.arange(start, start + n) % period
            out[rows] = table[:, idx]
        for j in self.direct:
            out[j] = self.profiles[j].samples(n, self.dt, start)
        return out


def _period_steps(p: LoadProfile, dt: float) -> int | None:
    if p.shape == "constant":
        return 1
    if p.shape == "csv" or p.freq_hz <= 0:
        return None
    steps = 1.0 / (p.freq_hz * dt)
    if steps < 1.0:  # several whole periods per step: the step average is the mean when f·Δ is whole
        cycles = p.freq_hz * dt
        return 1 if abs(cycles - round(cycles)) < 1e-9 else None
    return int(round(steps)) if abs(steps - round(steps)) < 1e-9 and steps <= 1e6 else None


def grid_samples(profiles: list[LoadProfile], start: int, n: int, dt: float) -> np.ndarray:
    """One-shot :class:`GridSampler` call (build the sampler once for repeated chunks)."""
    return GridSampler(profiles, dt)(start, n)
