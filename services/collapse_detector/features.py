"""Window features of the collapse detector (thesis §4.1.1, Algorithm 1; models.md "collapse detection").

Windows: N = 200 samples of the terminal voltage at Ts = 0.01 s, advancing by N − 1 = 199 samples
(Algorithm 1 lines 14–15: α1, α2 += N − 1, so consecutive windows share one sample).

Thesis feature: |FFT| of the window at f_s = 0.78125 Hz. A 200-point DFT has no bin there (its
bins are 0.5 Hz apart); 0.78125 Hz = 100 Hz / 128 is bin 2 of the 256-point transform that
MATLAB's documented idiom ``fft(y, 2^nextpow2(N)) / N`` produces, so the feature is
2·|Σ_n y[n] e^{−j2π f_s n Ts}| / N — the zero-padded DFT at exactly f_s with MATLAB's
single-sided amplitude scaling. Because f_s is not a bin of the 200 samples, the feature carries
the window's mean voltage (DC leakage, gain 2·|sin(Nω/2)/sin(ω/2)|/N ≈ 0.40) plus its trend: this
is what lets one number separate the stable region from the knee.

Richer feature set ("rich"): the thesis feature, the neighbouring zero-padded bins 0.390625,
1.171875 and 1.5625 Hz, the window mean voltage, its least-squares slope (V/s), the mean current
and the current-compensated voltage v̄ + ī·R_DC (R_DC = R_s + R_ts + R_tl of the pack at 50 % SOC,
eq. 5, 6, 10: the DC resistance, so a heavy load does not look like a low SOC).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from models.battery import DEFAULT_PACK, cell_elements

N_WINDOW = 200  # thesis §4.1 (window size N)
STRIDE = N_WINDOW - 1  # Algorithm 1, lines 14–15
F_S_HZ = 0.78125  # thesis §4.1 (selected frequency)
TS = 0.01  # thesis §4.1 (sampling time)
COLLAPSE_SOC = 0.10  # collapse region: SOC ≤ 10 % at the window's last sample (TA region starts at 10 %)
RICH_BINS_HZ = (0.390625, 0.78125, 1.171875, 1.5625)  # bins 1–4 of the 256-point zero-padded DFT
_e, _rs, _rts, _cts, _rtl, _ctl = cell_elements(0.5)
R_DC_OHM = (_rs + _rts + _rtl) * DEFAULT_PACK.r_scale  # ≈ 0.133 Ω for the 6S 6.6 Ah pack

FeatureKind = Literal["thesis", "rich"]
RICH_NAMES = ("fft_0.39", "fft_0.78", "fft_1.17", "fft_1.56", "v_mean", "v_slope", "i_mean", "v_comp")


class FeatureSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    kind: FeatureKind = "thesis"
    window: int = Field(default=N_WINDOW, ge=8, le=100_000)
    stride: int = Field(default=STRIDE, ge=1, le=100_000)
    ts: float = Field(default=TS, gt=0.0, le=10.0)
    f_s_hz: float = Field(default=F_S_HZ, gt=0.0)
    collapse_soc: float = Field(default=COLLAPSE_SOC, gt=0.0, lt=1.0)

    @property
    def names(self) -> tuple[str, ...]:
        return ("fft_0.78",) if self.kind == "thesis" else RICH_NAMES

    @property
    def dim(self) -> int:
        return len(self.names)


def _projection(settings: FeatureSettings) -> tuple[np.ndarray, np.ndarray]:
    """Complex DFT rows for the bins and the slope regressor (so every feature is one matrix product)."""
    n = np.arange(settings.window)
    freqs = (settings.f_s_hz,) if settings.kind == "thesis" else RICH_BINS_HZ
    e = np.exp(-2j * np.pi * np.outer(n * settings.ts, freqs))  # [N, B]
    t = n * settings.ts
    tc = t - t.mean()
    slope = tc / np.dot(tc, tc)  # least-squares slope weights
    return e, slope


class FeatureExtractor:
    """Features of windows [W, N] of voltage (and current for the rich set)."""

    def __init__(self, settings: FeatureSettings) -> None:
        self.settings = settings
        self._e, self._slope = _projection(settings)
        self._scale = 2.0 / settings.window

    def __call__(self, v: np.ndarray, i: np.ndarray | None = None) -> np.ndarray:
        v = np.atleast_2d(np.asarray(v, dtype=np.float64))
        if v.shape[1] != self.settings.window:
            raise ValueError(f"feature window has {v.shape[1]} samples, expected {self.settings.window}")
        mags = np.abs(v @ self._e) * self._scale
        if self.settings.kind == "thesis":
            return mags
        if i is None:
            raise ValueError("the rich feature set needs the current samples of the window")
        i = np.atleast_2d(np.asarray(i, dtype=np.float64))
        vm = v.mean(axis=1)
        im = i.mean(axis=1)
        return np.column_stack([mags, vm, v @ self._slope, im, vm + im * R_DC_OHM])


def window_starts(n_samples: int, settings: FeatureSettings) -> np.ndarray:
    """First sample of every complete window of a trace of ``n_samples``."""
    if n_samples < settings.window:
        return np.empty(0, dtype=np.int64)
    return np.arange(0, n_samples - settings.window + 1, settings.stride, dtype=np.int64)


def trace_windows(x: np.ndarray, settings: FeatureSettings) -> np.ndarray:
    """The windows [W, N] of a 1-D trace (a strided view, no copy)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    starts = window_starts(x.size, settings)
    if starts.size == 0:
        return np.empty((0, settings.window))
    view = np.lib.stride_tricks.sliding_window_view(x, settings.window)
    return view[starts]
