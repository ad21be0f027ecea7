"""Charge and energy bookkeeping per source: Coulomb counting (thesis eq. 1 and 82).

- Pack capacity in coulombs, thesis eq. 1: ``C_c = 3600 · C · f1 · f2`` (C in Ah, f1 the
  cycle-number factor, f2 the temperature factor; both 1 by default, models.md "Li-ion packs").
- State of charge, thesis eq. 82: ``SOC_{k+1} = SOC_k − i_k · Δ_k / C_c`` with i_k positive when
  the pack delivers current to the bus. Δ_k is the real time between two accepted samples,
  capped by the caller so that a gap is not integrated as one huge step.
- Fuel-cell hydrogen by Faraday's law: each cell of the stack oxidises i/(2F) mol/s of H2, so the
  stack of N cells (Aerostak: 35 cells, thesis Table 5) uses ``N · i · M_H2 / (2F)`` g/s.
- :func:`soc_from_voltage` inverts the Chen & Rincón-Mora pack curve (thesis eq. 4–5 with the
  coefficients and 6-series scaling of models.md) for an initial SOC when no saved state exists.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

FARADAY_C_PER_MOL = 96485.33212  # CODATA 2018
H2_G_PER_MOL = 2.01588  # molar mass of H2
SECONDS_PER_HOUR = 3600.0


def capacity_coulombs(capacity_ah: float, f1: float = 1.0, f2: float = 1.0) -> float:
    """Thesis eq. 1: C_c = 3600·C·f1·f2 (A·s)."""
    if capacity_ah <= 0 or f1 <= 0 or f2 <= 0:
        raise ValueError(f"capacity {capacity_ah} Ah, f1 {f1}, f2 {f2}: all must be > 0")
    return SECONDS_PER_HOUR * capacity_ah * f1 * f2


def hydrogen_grams(current_a: float, dt_s: float, cells: int) -> float:
    """H2 consumed by a PEM stack of ``cells`` cells carrying ``current_a`` for ``dt_s`` (Faraday)."""
    return cells * max(current_a, 0.0) * dt_s * H2_G_PER_MOL / (2.0 * FARADAY_C_PER_MOL)


SPLIT_WINDOW_S = 0.5


@dataclass
class Account:
    """Charge and energy through one source since its last reset (currents positive = delivering).

    Energy out and in are split on the net energy of short windows (``SPLIT_WINDOW_S``, 50 samples at
    100 Hz) rather than per sample: the per-sample split would rectify the current sensor's noise
    around zero (σ ≈ 0.05 A, one ADC LSB) into spurious energy both ways. Regeneration and recharge
    phases last seconds (braking), so the window keeps them. The net is exact either way.
    """

    charge_ah: float = 0.0  # net charge delivered (signed integral of i dt)
    energy_out_wh: float = 0.0  # energy delivered to the bus (closed windows)
    energy_in_wh: float = 0.0  # energy absorbed from the bus (supercapacitor recharge / regen)
    _win_wh: float = 0.0
    _win_s: float = 0.0

    def add(self, voltage: float, current: float, dt_s: float) -> None:
        self.charge_ah += current * dt_s / SECONDS_PER_HOUR
        self._win_wh += voltage * current * dt_s / SECONDS_PER_HOUR
        self._win_s += dt_s
        if self._win_s >= SPLIT_WINDOW_S - 1e-9:  # 50 × 0.01 s may sum to 0.4999…
            self._close_window()

    def _close_window(self) -> None:
        if self._win_wh >= 0:
            self.energy_out_wh += self._win_wh
        else:
            self.energy_in_wh -= self._win_wh
        self._win_wh = self._win_s = 0.0

    @property
    def out_wh(self) -> float:
        """Energy delivered, including the open window."""
        return self.energy_out_wh + max(self._win_wh, 0.0)

    @property
    def in_wh(self) -> float:
        """Energy absorbed, including the open window."""
        return self.energy_in_wh + max(-self._win_wh, 0.0)

    def reset(self) -> None:
        self.charge_ah = self.energy_out_wh = self.energy_in_wh = self._win_wh = self._win_s = 0.0


@dataclass
class CoulombCounter:
    """SOC of one pack by thesis eq. 82, kept within [0, 1] (saturations are counted)."""

    capacity_c: float  # C_c of eq. 1, A·s
    soc: float = 1.0
    saturations: int = 0

    def __post_init__(self) -> None:
        if not self.capacity_c > 0:
            raise ValueError(f"capacity {self.capacity_c} A·s must be > 0")
        if not 0.0 <= self.soc <= 1.0:
            raise ValueError(f"SOC {self.soc} must lie in [0, 1]")

    def step(self, current_a: float, dt_s: float) -> float:
        """Eq. 82: SOC_{k+1} = SOC_k − i_k·Δ/C_c; returns the new SOC."""
        soc = self.soc - current_a * dt_s / self.capacity_c
        if soc < 0.0 or soc > 1.0:
            self.saturations += 1
            soc = min(1.0, max(0.0, soc))
        self.soc = soc
        return soc

    def reset(self, soc: float) -> None:
        if not 0.0 <= soc <= 1.0 or math.isnan(soc):
            raise ValueError(f"SOC {soc} must lie in [0, 1]")
        self.soc = soc


# --- open-circuit estimate (Chen & Rincón-Mora cell, models.md "Li-ion packs") -------------
PACK_CELLS = 6  # thesis Table 4: 6 cells in series
CELL_REF_AH = 0.85  # the 850 mAh cell the coefficients were fitted on (models.md)


def cell_eo(soc: float) -> float:
    """E_o(SOC) of the cell, thesis eq. 5 with models.md coefficients (V)."""
    return -1.031 * math.exp(-35.0 * soc) + 3.685 + 0.2156 * soc - 0.1178 * soc**2 + 0.3201 * soc**3


def cell_rs(soc: float) -> float:
    """Series resistance R_s(SOC) of the cell, thesis eq. 6 with models.md coefficients (Ω)."""
    return 0.1562 * math.exp(-24.37 * soc) + 0.07446


def pack_voltage(soc: float, current_a: float, capacity_ah: float) -> float:
    """Quasi-static pack terminal voltage E_o − i·R_s (eq. 4 without the RC transients)."""
    r_scale = PACK_CELLS * CELL_REF_AH / capacity_ah  # models.md: resistances × 6 × (0.85/6.6)
    return PACK_CELLS * cell_eo(soc) - current_a * cell_rs(soc) * r_scale


def soc_from_voltage(voltage: float, current_a: float, capacity_ah: float) -> float:
    """SOC whose quasi-static terminal voltage is ``voltage`` at ``current_a`` (bisection).

    The curve is monotone in SOC (E_o rises, R_s falls), so bisection is exact to 1e-6. The
    RC branches of eq. 2–3 are ignored: the estimate is good for a pack at rest or under a steady
    load and is only used when no saved SOC exists (reported as an estimate).
    """
    lo, hi = 0.0, 1.0
    if voltage <= pack_voltage(lo, current_a, capacity_ah):
        return 0.0
    if voltage >= pack_voltage(hi, current_a, capacity_ah):
        return 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if pack_voltage(mid, current_a, capacity_ah) < voltage:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def supercap_soc(voltage: float, rated_v: float) -> float:
    """Stored-energy fraction of the supercapacitor, E/E_max = (V/V_rated)² (thesis Table 6: 24 V)."""
    return min(1.0, max(0.0, (voltage / rated_v) ** 2))
