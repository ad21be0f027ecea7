"""The Chen & Rincón-Mora pack elements (thesis eq. 5–10) over numpy arrays of SOC, with derivatives.

Every element is models.battery's one function per equation (``cell_elements``, ``e_o``, ``r_s`` and
their derivatives ``de_o_dsoc``, ``dr_s_dsoc``) evaluated on arrays; here only the cell → pack scaling
of PackParams (voltages × v_scale, resistances × r_scale, capacitances × c_scale) and the SOC clip of
``cell_elements`` are applied (docs/equations.md "Helpers that evaluate the same equations in bulk").
"""

from __future__ import annotations

import numpy as np

from models import battery as mb
from models.battery import DEFAULT_PACK, PackParams


def _soc(soc: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(soc, dtype=float), 0.0, 1.0)


def ocv(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """E_o(SOC) of the pack, eq. 9 (``models.battery.e_o``) [V]."""
    return p.v_scale * mb.e_o(_soc(soc))


def docv_dsoc(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """dE_o/dSOC of the pack (``models.battery.de_o_dsoc``, the derivative of eq. 9) [V per unit SOC]."""
    return p.v_scale * mb.de_o_dsoc(_soc(soc))


def r_series(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """R_s(SOC) of the pack, eq. 10 (``models.battery.r_s``) [Ω]."""
    return p.r_scale * mb.r_s(_soc(soc))


def dr_series_dsoc(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """dR_s/dSOC (``models.battery.dr_s_dsoc``, the derivative of eq. 10) [Ω per unit SOC]."""
    return p.r_scale * mb.dr_s_dsoc(_soc(soc))


def rc_elements(soc: np.ndarray, p: PackParams = DEFAULT_PACK) -> tuple[np.ndarray, ...]:
    """(R_ts, C_ts, R_tl, C_tl) of the pack, eq. 5–8 (``models.battery.cell_elements``: clip and capacitance floor)."""
    _eo, _rs, rts, cts, rtl, ctl = mb.cell_elements(np.asarray(soc, dtype=float))
    return p.r_scale * rts, p.c_scale * cts, p.r_scale * rtl, p.c_scale * ctl


def steady_voltage(soc: np.ndarray, current: np.ndarray, p: PackParams = DEFAULT_PACK) -> np.ndarray:
    """Terminal voltage with the RC branches settled at a held current: E_o − i (R_s + R_ts + R_tl) (eq. 4)."""
    rts, _, rtl, _ = rc_elements(soc, p)
    return ocv(soc, p) - current * (r_series(soc, p) + rts + rtl)
