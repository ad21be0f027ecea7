"""Window features of the collapse detector (thesis §4.1.1, Algorithm 1; docs/models.md "collapse detection").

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

Robust set ("robust", the default model's): inputs that do not hinge on the absolute voltage,
computed by a per-pack state carried from window to window (:class:`RobustState`):
- ``r_hat``: internal resistance by recursive least squares on ΔV/ΔI (v = E − R i ⇒ ΔV = −R ΔI)
  between successive 0.1 s means inside the window (steps of ≥ 0.2 A), with forgetting factor
  λ per window and the nominal R_s as prior (the load-compensated estimate PX4's battery
  estimator uses);
- ``v_comp``: the compensated voltage v̄ + ī R̂ + x̂_ts + x̂_tl, the RC-branch voltages from the
  nominal branches (eq. 2–3 at 50 % SOC) scaled by R̂/R_s driven by the measured current —
  an open-circuit-voltage estimate;
- ``dvdq_<H>``: its slope per charge drawn (V/Ah, positive = falling), exponentially weighted
  least squares over the last H Ah (weights e^{−ΔQ/H}, so rests do not age the history): the knee
  shows as a steep rise of dE_o/dQ that neither the ±1 % OCV nor the ±10 % capacity spread moves
  much (d ln(dE_o/dSOC) / dSOC ≈ −35 near 10 %: ±10 % capacity ≈ ±0.3 points of SOC);
- ``warm``: charge drawn since reset over WARM_AH, so the network knows how much history the
  slopes have;
- the thesis FFT bins, the window mean voltage and current.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from models.battery import DEFAULT_PACK, cell_elements
from services.collapse_detector import pack_model as pm

N_WINDOW = 200  # thesis §4.1 (window size N)
STRIDE = N_WINDOW - 1  # Algorithm 1, lines 14–15
F_S_HZ = 0.78125  # thesis §4.1 (selected frequency)
TS = 0.01  # thesis §4.1 (sampling time)
COLLAPSE_SOC = 0.10  # collapse region: SOC ≤ 10 % at the window's last sample (TA region starts at 10 %)
# The robust model's collapse region ends at 8 %: with γ = 0.2 on output 1 (thesis), a sharp network raises
# its alarm ≈ 0.3–0.5 points of SOC *before* its region starts (output 0.2 < 0.5), so a region starting
# at 10 % alarms at ≈ 10.5 % (FA); starting it at 8 % puts the alarm in the middle of the TA band
# (10 … 7 %). Measured in the README ("Why the collapse region of the default model ends at 8 %").
ROBUST_COLLAPSE_SOC = 0.08
RICH_BINS_HZ = (0.390625, 0.78125, 1.171875, 1.5625)  # bins 1–4 of the 256-point zero-padded DFT
_e, _rs, _rts, _cts, _rtl, _ctl = cell_elements(0.5)
R_DC_OHM = (_rs + _rts + _rtl) * DEFAULT_PACK.r_scale  # ≈ 0.133 Ω for the 6S 6.6 Ah pack

FeatureKind = Literal["thesis", "rich", "robust"]
RICH_NAMES = ("fft_0.39", "fft_0.78", "fft_1.17", "fft_1.56", "v_mean", "v_slope", "i_mean", "v_comp")
HORIZONS_AH = (0.01, 0.03, 0.1, 0.3)  # slope horizons: ≈ 0.15, 0.5, 1.5, 4.5 points of SOC of 6.6 Ah
ROBUST_NAMES = ("fft_0.39", "fft_0.78", "fft_1.17", "fft_1.56", "v_mean", "i_mean", "r_hat", "v_comp",
                *(f"dvdq_{h:g}" for h in HORIZONS_AH), "warm")
RLS_LAMBDA = 0.99  # forgetting per window (≈ 200 s memory)
RLS_PRIOR_A2 = 4.0  # prior weight of the nominal R_s, in A² of current steps
RLS_MIN_STEP_A = 0.2  # current steps smaller than this carry mostly quantisation (LSB 0.156 A)
RLS_SUB = 10  # samples per sub-mean (0.1 s): ΔV/ΔI between sub-means, RC branches (τ ≥ 20 s) still
WARM_AH = 0.3  # the longest horizon
SLOPE_CLIP = (-5.0, 50.0)  # V/Ah; the knee of the 6S 6.6 Ah pack stays below ≈ 15 V/Ah above 2 % SOC
R_S_NOM = float(pm.r_series(0.5))  # nominal R_s of the pack at 50 % SOC (eq. 10): the RLS prior
_RC_NOM = [float(x) for x in pm.rc_elements(0.5)]  # nominal R_ts, C_ts, R_tl, C_tl (eq. 5–8)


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
        return {"thesis": ("fft_0.78",), "rich": RICH_NAMES, "robust": ROBUST_NAMES}[self.kind]

    @property
    def stateful(self) -> bool:
        return self.kind == "robust"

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

    def __call__(self, v: np.ndarray, i: np.ndarray | None = None, state: RobustState | None = None,
                 rows: np.ndarray | None = None) -> np.ndarray:
        """Features of windows [W, N]; the robust set also needs the packs' ``state`` (rows of it)."""
        v = np.atleast_2d(np.asarray(v, dtype=np.float64))
        if v.shape[1] != self.settings.window:
            raise ValueError(f"feature window has {v.shape[1]} samples, expected {self.settings.window}")
        mags = np.abs(v @ self._e) * self._scale
        if self.settings.kind == "thesis":
            return mags
        if i is None:
            raise ValueError(f"the {self.settings.kind} feature set needs the current samples of the window")
        i = np.atleast_2d(np.asarray(i, dtype=np.float64))
        if self.settings.kind == "robust":
            if state is None:
                raise ValueError("the robust feature set needs the packs' RobustState")
            rows = np.arange(len(v)) if rows is None else rows
            return np.column_stack([mags, state.update(rows, v, i, self.settings.ts, self.settings.stride)])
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


class RobustState:
    """Per-pack history of the robust features (arrays [P]); see the module docstring."""

    def __init__(self, n: int) -> None:
        self.s_ii = np.zeros(n)
        self.s_iv = np.zeros(n)
        self.x_rc = np.zeros((n, 2))
        self.q = np.zeros(n)
        self.sums = np.zeros((5, n, len(HORIZONS_AH)))  # S0, Sq, Sv, Sqq, Sqv per horizon

    def reset(self, rows: np.ndarray) -> None:
        self.s_ii[rows] = self.s_iv[rows] = self.q[rows] = 0.0
        self.x_rc[rows] = 0.0
        self.sums[:, rows] = 0.0

    def update(self, rows: np.ndarray, v: np.ndarray, i: np.ndarray, ts: float, stride: int) -> np.ndarray:
        """Advance the rows' state by one window each and return [W, 8] (v_mean … warm)."""
        n = v.shape[1]
        vm, im = v.mean(axis=1), i.mean(axis=1)
        # RLS on ΔV/ΔI between 0.1 s sub-means (v = E − R i): R̂ = (w0 R0 + Σ −ΔV ΔI) / (w0 + Σ ΔI²)
        m = (n // RLS_SUB) * RLS_SUB
        dv = np.diff(v[:, :m].reshape(len(v), -1, RLS_SUB).mean(axis=2), axis=1)
        di = np.diff(i[:, :m].reshape(len(i), -1, RLS_SUB).mean(axis=2), axis=1)
        use = np.abs(di) >= RLS_MIN_STEP_A
        self.s_ii[rows] = RLS_LAMBDA * self.s_ii[rows] + (di * di * use).sum(axis=1)
        self.s_iv[rows] = RLS_LAMBDA * self.s_iv[rows] - (di * dv * use).sum(axis=1)
        r_hat = (RLS_PRIOR_A2 * R_S_NOM + self.s_iv[rows]) / (RLS_PRIOR_A2 + self.s_ii[rows])
        r_hat = np.clip(r_hat, 0.2 * R_S_NOM, 5.0 * R_S_NOM)
        # RC-branch voltages (eq. 2–3, exact for the window's mean current), scaled by R̂ / R_s
        new = i[:, n - stride:]
        t_new = stride * ts
        i_new = new.mean(axis=1)
        rts, cts, rtl, ctl = _RC_NOM
        a = np.exp(-t_new / np.array([rts * cts, rtl * ctl]))
        scale = (r_hat / R_S_NOM)[:, None]
        x = self.x_rc[rows] * a + (1.0 - a) * np.array([rts, rtl]) * scale * i_new[:, None]
        self.x_rc[rows] = x
        v_comp = vm + im * r_hat + x.sum(axis=1)
        # exponentially weighted LS of v_comp on charge q' = Q_j − Q_now (≤ 0), weights e^{−ΔQ/H}
        dq = (i_new * t_new / 3600.0)[:, None]
        f = np.exp(-np.abs(dq) / np.asarray(HORIZONS_AH))
        s0, sq, sv, sqq, sqv = self.sums[:, rows]
        s0, sq, sv, sqq, sqv = (f * s0, f * (sq - dq * s0), f * sv, f * (sqq - 2 * dq * sq + dq * dq * s0),
                                f * (sqv - dq * sv))
        s0 = s0 + 1.0
        sv = sv + v_comp[:, None]
        self.sums[:, rows] = np.stack([s0, sq, sv, sqq, sqv])
        self.q[rows] += dq[:, 0]
        eps = (0.05 * np.asarray(HORIZONS_AH)) ** 2  # regularises the first windows (little spread in q)
        slope = (s0 * sqv - sq * sv) / (s0 * sqq - sq * sq + s0 * s0 * eps)
        dvdq = np.clip(-slope, *SLOPE_CLIP)  # V/Ah, positive = voltage falling with charge drawn
        warm = np.clip(self.q[rows] / WARM_AH, 0.0, 1.0)
        return np.column_stack([vm, im, r_hat, v_comp, dvdq, warm])
