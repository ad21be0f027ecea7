"""Supercapacitor on the bus: capacitance, ESR and leakage (thesis Table 6, §3.7).

The thesis gives 24 V and 3 F and names no datasheet; the module is modelled as an ideal capacitor C
in series with an ESR and with a leakage resistor across C (docs/models.md "Supercapacitor")::

    V = v_C − i·ESR                              (terminal, i > 0 delivering)
    dv_C/dt = −i/C − v_C/(R_leak·C)              (integrated exactly for a held current)

It sits directly on the bus (no converter), so it absorbs regeneration and is recharged by the
other sources.
"""

from __future__ import annotations

import math

from pydantic import Field

from common.config import StrictModel

CAPACITANCE_F = 3.0  # thesis Table 6
RATED_V = 24.0  # thesis Table 6


class SupercapParams(StrictModel):
    """Thesis Table 6: 24 V, 3 F. ESR and leakage are not in the thesis (docs/models.md "Supercapacitor")."""

    capacitance_f: float = Field(default=CAPACITANCE_F, gt=0.0, description="Table 6")
    rated_v: float = Field(default=RATED_V, gt=0.0, description="Table 6")
    esr_ohm: float = Field(default=0.05, gt=0.0, description="docs/models.md: typical order for a small module")
    leakage_ohm: float = Field(default=100e3, gt=0.0, description="0.24 mA at 24 V: typical module leakage")


def stored_energy_j(capacitance_f: float, v_c: float) -> float:
    """Energy in the capacitor: E = C·v_C²/2 [J]."""
    return 0.5 * capacitance_f * v_c * v_c


def energy_fraction(voltage: float, rated_v: float) -> float:
    """Stored-energy fraction E/E_max = (V/V_rated)², clipped to [0, 1] (the supercapacitor's "SOC")."""
    return min(1.0, max(0.0, (voltage / rated_v) ** 2))


class Supercap:
    """Ideal capacitor C in series with an ESR, a leakage resistor across C (module docstring).

    State update over the step with the bus current i held: v_C(Δ) = v_C·e^(−Δ/τ) − i·R_leak·(1 − e^(−Δ/τ)),
    τ = R_leak·C: the exact solution of the module's ODE.
    """

    __slots__ = ("p", "v_c", "_decay", "_gain", "leak_energy_j")

    def __init__(self, params: SupercapParams, v0: float, dt: float) -> None:
        self.p = params
        self.v_c = float(v0)
        tau = params.leakage_ohm * params.capacitance_f
        self._decay = math.exp(-dt / tau)
        self._gain = params.leakage_ohm * (1.0 - self._decay)  # ∫ response to a held current, per A
        self.leak_energy_j = 0.0

    def r_eff(self, dt: float) -> float:
        """Resistance the bus solver sees: ESR + Δ/(2C).

        With the current held over the step, v_C falls by i·Δ/C; its mean over the step is
        v_C − i·Δ/(2C). Using that mean as the source voltage makes terminal energy + ESR loss equal the
        stored-energy change exactly (midpoint rule), so the bus ledger conserves energy.
        """
        return self.p.esr_ohm + dt / (2.0 * self.p.capacitance_f)

    @property
    def stored_energy_j(self) -> float:
        return stored_energy_j(self.p.capacitance_f, self.v_c)

    def step(self, current: float, dt: float) -> None:
        v0 = self.v_c
        v1 = v0 * self._decay - current * self._gain
        # leakage energy: v_C²/R_leak over the step (trapezoid; ≪ 1 mW anyway)
        self.leak_energy_j += 0.5 * (v0 * v0 + v1 * v1) / self.p.leakage_ohm * dt
        self.v_c = v1
