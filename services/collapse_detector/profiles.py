"""Load-current profiles of the training grid (thesis §4.1.1); the field-like loads are in loads.py.

Thesis grid: constant, square, sine and triangle currents of magnitude I = 1…10 A at oscillation
frequencies 0.01, 0.1, 1, 10, 100, 1000 Hz, sampled at Ts = 0.01 s. The waves are discharge-only
loads between 0 and I (the thesis's test 1 switches a bulb ON and OFF): square = I for the first
half period and 0 for the second; sine = I·(1 + sin 2πft)/2; triangle = 0 → I → 0.

Loads faster than the sampling rate: every sample is the exact AVERAGE of the waveform over its
interval [k·Ts, (k+1)·Ts), computed from the waveform's closed-form integral F(t):
i_k = (F((k+1)Ts) − F(k·Ts)) / Ts. This is the charge the pack really delivers in that interval
(so SOC and the RC states are exact under the zero-order-hold model) and it is what an
anti-aliased current measurement reports; 100 Hz and 1000 Hz waves average to I/2 exactly.
A constant current has no frequency: the grid holds it once per magnitude (190 distinct
discharges; the 240-profile grid repeats each constant six times).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

SHAPES = ("constant", "square", "sine", "triangle")
MAGNITUDES_A = tuple(float(a) for a in range(1, 11))  # thesis §4.1.1
FREQUENCIES_HZ = (0.01, 0.1, 1.0, 10.0, 100.0, 1000.0)  # thesis §4.1.1
TS = 0.01  # sampling time, thesis §4.1 (Ts = 0.01 s)


@dataclass(frozen=True)
class Profile:
    shape: str
    amplitude_a: float
    freq_hz: float = 0.0

    @property
    def name(self) -> str:
        return f"{self.shape}:{self.amplitude_a:g}A" + (f"@{self.freq_hz:g}Hz" if self.shape != "constant" else "")


def thesis_grid(dedupe_constant: bool = True) -> list[Profile]:
    out: list[Profile] = []
    for shape in SHAPES:
        for a in MAGNITUDES_A:
            if shape == "constant" and dedupe_constant:
                out.append(Profile(shape, a))
                continue
            out.extend(Profile(shape, a, f) for f in FREQUENCIES_HZ)
    return out


def _integral_unit(shape: str, t: np.ndarray, f: float) -> np.ndarray:
    """∫_0^t w(τ) dτ of the unit waveform w ∈ [0, 1] (closed form)."""
    if shape == "constant":
        return t
    x = t * f
    cyc = np.floor(x)
    p = x - cyc
    if shape == "square":
        return (0.5 * cyc + np.minimum(p, 0.5)) / f
    if shape == "triangle":
        g = np.where(p < 0.5, p * p, 2.0 * p - p * p - 0.5)
        return (0.5 * cyc + g) / f
    if shape == "sine":
        w = 2.0 * np.pi * f
        return 0.5 * t + (1.0 - np.cos(w * t)) / (2.0 * w)
    raise ValueError(f"unknown load shape {shape!r} (expected one of {', '.join(SHAPES)})")


def sampled_currents(profiles: list[Profile], k0: int, n: int, ts: float = TS) -> np.ndarray:
    """Interval-averaged currents [P, n] for steps k0 … k0+n−1."""
    t = (k0 + np.arange(n + 1, dtype=np.float64)) * ts
    out = np.empty((len(profiles), n))
    for j, p in enumerate(profiles):
        F = _integral_unit(p.shape, t, p.freq_hz)
        out[j] = np.diff(F) * (p.amplitude_a / ts)
    return out


def grid_chunks(profiles: list[Profile], chunk_steps: int, ts: float = TS) -> Iterator[np.ndarray]:
    """Endless generator of current chunks for :func:`models.battery.discharge_batch`."""
    k0 = 0
    while True:
        yield sampled_currents(profiles, k0, chunk_steps, ts)
        k0 += chunk_steps
