"""The Chen & Rincón-Mora pack elements (thesis eq. 5–10) vectorised over numpy arrays, with derivatives.

models.battery evaluates the elements with scalar math (one pack) or inside its batch solver; the
estimator and the features here need them for arrays of SOCs and their SOC derivatives (the EKF's
measurement Jacobian). The coefficients are models.battery's K1…K21 and the cell → pack scaling its
PackParams (voltages × v_scale, resistances × r_scale, capacitances × c_scale; capacitances held at
their SOC_C_FLOOR value below it).
"""

from __future__ import annotations

import numpy as np

from models import battery as mb
from models.battery import DEFAULT_PACK, PackParams


def ocv(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """E_o(SOC) of the pack, eq. 9 [V]."""
    s = np.clip(soc, 0.0, 1.0)
    return p.v_scale * (-mb.K1 * np.exp(-mb.K2 * s) + mb.K3 + mb.K4 * s - mb.K5 * s * s + mb.K6 * s**3)


def docv_dsoc(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """dE_o/dSOC of the pack (derivative of eq. 9) [V per unit SOC]."""
    s = np.clip(soc, 0.0, 1.0)
    return p.v_scale * (mb.K1 * mb.K2 * np.exp(-mb.K2 * s) + mb.K4 - 2.0 * mb.K5 * s + 3.0 * mb.K6 * s * s)


def r_series(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """R_s(SOC) of the pack, eq. 10 [Ω]."""
    return p.r_scale * (mb.K19 * np.exp(-mb.K20 * np.clip(soc, 0.0, 1.0)) + mb.K21)


def dr_series_dsoc(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """dR_s/dSOC (derivative of eq. 10) [Ω per unit SOC]."""
    return -p.r_scale * mb.K19 * mb.K20 * np.exp(-mb.K20 * np.clip(soc, 0.0, 1.0))


def rc_elements(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> tuple[np.ndarray, ...]:
    """(R_ts, C_ts, R_tl, C_tl) of the pack, eq. 5–8 (capacitance floor as models.battery)."""
    s = np.clip(soc, 0.0, 1.0)
    sc = np.maximum(s, mb.SOC_C_FLOOR)
    rts = p.r_scale * (mb.K7 * np.exp(-mb.K8 * s) + mb.K9)
    cts = p.c_scale * (-mb.K13 * np.exp(-mb.K14 * sc) + mb.K15)
    rtl = p.r_scale * (mb.K10 * np.exp(-mb.K11 * s) + mb.K12)
    ctl = p.c_scale * (-mb.K16 * np.exp(-mb.K17 * sc) + mb.K18)
    return rts, cts, rtl, ctl


def steady_voltage(soc: np.ndarray, current: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """Terminal voltage with the RC branches settled at a held current: E_o − i (R_s + R_ts + R_tl) (eq. 4)."""
    rts, _, rtl, _ = rc_elements(soc, p)
    return ocv(soc, p) - current * (r_series(soc, p) + rts + rtl)
