"""Charge bookkeeping: pack capacity (thesis eq. 1), Coulomb counting (eq. 82), fuel-cell hydrogen (Faraday).

- Capacity, eq. 1: ``C_c = 3600 · C · f1 · f2`` A·s (C in Ah, f1 the cycle-number factor, f2 the
  temperature factor; both 1 by default, docs/models.md "Li-ion packs").
- State of charge, eq. 82: ``SOC_{k+1} = SOC_k − i_k · Δ / C_c`` with i_k > 0 when the pack delivers
  current. It is also the exact solution of the model's eq. 1 for a current held over the step,
  so the simulated pack, the batch discharge and the power manager's counter share it.
- Hydrogen by Faraday's law: each cell of a PEM stack oxidises i/(2F) mol/s of H2, so a stack of N
  cells (Aerostak: 35, thesis Table 5) uses ``N · i · M_H2 / (2F)`` g/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import overload

import numpy as np

FARADAY_C_PER_MOL = 96485.33212  # Faraday constant, CODATA 2018
H2_G_PER_MOL = 2.01588  # molar mass of H2
SECONDS_PER_HOUR = 3600.0

def capacity_coulombs(capacity_ah: float, f1: float = 1.0, f2: float = 1.0) -> float:
    """Thesis eq. 1: C_c = 3600·C·f1·f2 [A·s]."""
    if not (capacity_ah > 0 and f1 > 0 and f2 > 0):
        raise ValueError(f"capacity {capacity_ah} Ah, f1 {f1}, f2 {f2}: all must be > 0")
    return SECONDS_PER_HOUR * capacity_ah * f1 * f2


@overload
def soc_after(soc: float, charge_c: float, capacity_c: float) -> float: ...
@overload
def soc_after(soc: np.ndarray, charge_c: np.ndarray, capacity_c: float | np.ndarray) -> np.ndarray: ...
def soc_after(soc: float | np.ndarray, charge_c: float | np.ndarray,
              capacity_c: float | np.ndarray) -> float | np.ndarray:
    """Thesis eq. 82 over any stretch: SOC − q / C_c for the charge q = Σ i_k·Δ delivered [A·s].

    Works on floats and on numpy arrays (the batch discharge passes the cumulative charge).
    """
    return soc - charge_c / capacity_c


def soc_step(soc: float, current_a: float, dt_s: float, capacity_c: float) -> float:
    """Thesis eq. 82: SOC_{k+1} = SOC_k − i_k·Δ / C_c (no clipping)."""
    return soc - current_a * dt_s / capacity_c


def hydrogen_g_per_coulomb(cells: int) -> float:
    """M1 (Faraday): H2 a stack of ``cells`` cells consumes per coulomb through it: N · M_H2 / (2F) [g/C]."""
    return cells * H2_G_PER_MOL / (2.0 * FARADAY_C_PER_MOL)


def hydrogen_grams(current_a: float, dt_s: float, cells: int) -> float:
    """H2 consumed by a PEM stack of ``cells`` cells carrying ``current_a`` for ``dt_s`` (Faraday) [g].

    A diode-isolated stack cannot run backwards: negative currents consume nothing.
    """
    return hydrogen_g_per_coulomb(cells) * max(current_a, 0.0) * dt_s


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
        """Eq. 82 for one sample; returns the new SOC (clipped to [0, 1])."""
        soc = soc_step(self.soc, current_a, dt_s, self.capacity_c)
        if soc < 0.0 or soc > 1.0:
            self.saturations += 1
            soc = min(1.0, max(0.0, soc))
        self.soc = soc
        return soc

    def reset(self, soc: float) -> None:
        if not 0.0 <= soc <= 1.0 or math.isnan(soc):
            raise ValueError(f"SOC {soc} must lie in [0, 1]")
        self.soc = soc


SPLIT_WINDOW_S = 0.5  # energy in/out split window (see Account)


@dataclass
class Account:
    """Charge and energy through one source since its last reset (currents positive = delivering).

    The charge is eq. 82's integral ∫ i dt in Ah. Energy out and in are split on the net energy of
    short windows (``SPLIT_WINDOW_S``, 50 samples at 100 Hz) rather than per sample: the per-sample
    split would rectify a current sensor's noise around zero (σ ≈ 0.05 A, one ADC count) into
    spurious energy both ways. Regeneration and recharge phases last seconds (braking), so the
    window keeps them. The net is exact either way.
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
