"""Model-based SOC estimate: an extended Kalman filter on the Chen & Rincón-Mora pack (thesis §2.1) per window.

State x = (SOC, x2, x3): SOC and the two RC-branch voltages (eq. 1–3), the nominal 6S 6.6 Ah pack
(the estimator does not know the spread of the real pack). One predict + update per window of
Algorithm 1, from the window's mean current ī over its new samples (duration T) and its mean
terminal voltage v̄ — exact for the linear parts (eq. 1 is linear in i; eq. 4 is linear in i, so
means commute) and a ≤ 2 s hold of the RC inputs (τ ≥ 20 s):

    predict  SOC' = SOC − ī T / C_c                 (eq. 1, Coulomb counting)
             x_j' = a_j x_j + (1 − a_j) R_j ī,      a_j = exp(−T / (R_j C_j))   (eq. 2, 3 exact)
    update   v̄ = E_o(SOC) − x2 − x3 − ī R_s(SOC)   (eq. 4),
             H = [dE_o/dSOC − ī dR_s/dSOC, −1, −1]

F = diag(1, a2, a3) (the SOC dependence of R_j, C_j in the transition is second order over 2 s).
The noises say what the nominal model does not know: the SOC random walk covers the current
sensor's ±0.4 A offset and the ±10 % capacity (``Q_SOC_A``), the measurement noise the ±1 % OCV
spread (σ ≈ 0.6 % of E_o) and the ×0.8–1.3 resistance spread at the present current.
Alarm: estimated SOC ≤ 10 % (CT_SOC). Cross-checked step by step against filterpy's
ExtendedKalmanFilter in the tests; vectorised here because the studies run hundreds of packs.
"""

from __future__ import annotations

import numpy as np

from models.battery import CUTOFF_V, DEFAULT_PACK, PackParams
from services.collapse_detector import pack_model as pm

Q_SOC_A = 1.5  # A: equivalent white current error per window (offset ±0.4 A plus capacity spread, tuned)
Q_RC_V = 0.005  # V per window: RC-branch process noise (C ±20 %, R ×0.8–1.3)
R_OCV_REL = 0.006  # σ of E_o relative (uniform ±1 % → 0.58 %)
R_RES_REL = 0.15  # σ of the resistances relative (uniform ×0.8–1.3 → ≈ 0.14)
R_ADC_V = 0.01  # V: ADC quantisation and noise of a window mean
P0_SOC = 0.05  # σ of the initial SOC (the power manager's value after a reset)
P0_RC_V = 0.05  # σ of the initial RC voltages
CURRENT_TAU_S = 60.0  # averaging of the current used for the time-to-cutoff estimate
_SOC_GRID = np.linspace(0.0, 0.6, 1201)


class PackEKF:
    """EKF of P packs at once (arrays [P]; row subsets via ``rows``)."""

    def __init__(self, n: int, soc0: float | np.ndarray = 1.0, params: PackParams = DEFAULT_PACK,
                 p0_soc: float = P0_SOC) -> None:
        self.p = params
        self.x = np.zeros((n, 3))
        self.P = np.zeros((n, 3, 3))
        self.i_avg = np.zeros(n)
        self.reset(np.arange(n), soc0, p0_soc)

    def reset(self, rows: np.ndarray, soc0: float | np.ndarray, p0_soc: float = P0_SOC) -> None:
        self.x[rows] = 0.0
        self.x[rows, 0] = soc0
        self.P[rows] = np.diag([p0_soc**2, P0_RC_V**2, P0_RC_V**2])
        self.i_avg[rows] = 0.0

    def transition(self, rows: np.ndarray, i_mean: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x', F) of the predict step for the rows' states."""
        x = self.x[rows]
        rts, cts, rtl, ctl = pm.rc_elements(x[:, 0], self.p)
        a2 = np.exp(-dt / (rts * cts))
        a3 = np.exp(-dt / (rtl * ctl))
        xn = np.column_stack([x[:, 0] - i_mean * dt / self.p.capacity_as,
                              a2 * x[:, 1] + (1 - a2) * rts * i_mean,
                              a3 * x[:, 2] + (1 - a3) * rtl * i_mean])
        F = np.zeros((len(rows), 3, 3))
        F[:, 0, 0], F[:, 1, 1], F[:, 2, 2] = 1.0, a2, a3
        return xn, F

    def process_noise(self, dt: np.ndarray) -> np.ndarray:
        q = np.zeros((len(dt), 3, 3))
        q[:, 0, 0] = (Q_SOC_A * dt / self.p.capacity_as) ** 2
        q[:, 1, 1] = q[:, 2, 2] = Q_RC_V**2
        return q

    def measurement(self, x: np.ndarray, i_mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h(x), H) of eq. 4 for states [R, 3] at the window's mean current."""
        s = x[:, 0]
        h = pm.ocv(s, self.p) - x[:, 1] - x[:, 2] - i_mean * pm.r_series(s, self.p)
        H = np.column_stack([pm.docv_dsoc(s, self.p) - i_mean * pm.dr_series_dsoc(s, self.p),
                             -np.ones_like(s), -np.ones_like(s)])
        return h, H

    def measurement_noise(self, x: np.ndarray, i_mean: np.ndarray) -> np.ndarray:
        s = x[:, 0]
        r_tot = pm.r_series(s, self.p) + pm.rc_elements(s, self.p)[0]
        return (R_OCV_REL * pm.ocv(s, self.p)) ** 2 + (R_RES_REL * r_tot * i_mean) ** 2 + R_ADC_V**2

    def step(self, rows: np.ndarray, v_mean: np.ndarray, i_mean: np.ndarray, dt: np.ndarray) -> None:
        """Predict over ``dt`` s at ``i_mean`` and update with the mean terminal voltage ``v_mean``."""
        dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), (len(rows),))
        xn, F = self.transition(rows, i_mean, dt)
        Pn = F @ self.P[rows] @ F.transpose(0, 2, 1) + self.process_noise(dt)
        h, H = self.measurement(xn, i_mean)
        S = np.einsum("ri,rij,rj->r", H, Pn, H) + self.measurement_noise(xn, i_mean)
        K = np.einsum("rij,rj->ri", Pn, H) / S[:, None]
        self.x[rows] = xn + K * (v_mean - h)[:, None]
        ikh = np.eye(3)[None] - K[:, :, None] * H[:, None, :]
        self.P[rows] = ikh @ Pn  # (I − K H) P⁻, the filterpy form
        w = 1.0 - np.exp(-dt / CURRENT_TAU_S)
        self.i_avg[rows] += w * (i_mean - self.i_avg[rows])

    def soc(self, rows: np.ndarray | None = None) -> np.ndarray:
        return self.x[:, 0] if rows is None else self.x[rows, 0]

    def soc_sigma(self, rows: np.ndarray | None = None) -> np.ndarray:
        P = self.P if rows is None else self.P[rows]
        return np.sqrt(np.maximum(P[:, 0, 0], 0.0))

    def time_to_cutoff(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Seconds until the steady terminal voltage at the averaged present load reaches the 18 V cutoff
        (NaN without load): (SOC − SOC_cut) · C_c / ī, SOC_cut solving E_o − ī ΣR = 18 V (eq. 4 settled)."""
        rows = np.arange(len(self.x)) if rows is None else rows
        i = self.i_avg[rows]
        soc_cut = cutoff_soc(i, self.p)
        t = (self.x[rows, 0] - soc_cut) * self.p.capacity_as / np.where(i > 0.05, i, np.nan)
        return np.maximum(t, 0.0)


def cutoff_soc(current: np.ndarray, params: PackParams = DEFAULT_PACK, cutoff_v: float = CUTOFF_V) -> np.ndarray:
    """The SOC at which the settled terminal voltage under ``current`` equals the cutoff (grid of 0.05 %)."""
    v = pm.steady_voltage(_SOC_GRID[None, :], np.asarray(current, dtype=np.float64)[:, None], params)
    below = v <= cutoff_v  # monotone in SOC: True up to the cutoff SOC
    k = below.sum(axis=1)  # grid points at or below the cutoff
    return np.where(k > 0, _SOC_GRID[np.maximum(k - 1, 0)], 0.0)
