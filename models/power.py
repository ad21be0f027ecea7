"""Supercapacitor, PEM fuel cell and the passive-parallel bus solver (thesis §3.5–3.7, §4.4, Fig. 43).

Topology (models.md "Power topology"): battery 1 (S1, D1), battery 2 (S2, D2), supercapacitor (S3)
and fuel cell (S4, diode-isolated) all sit directly on one bus; there is no converter. Each step
the bus voltage V is the root of

    f(V) = Σ_k i_k(V) − i_load(V) = 0

with every source current i_k(V) non-increasing in V:

- pack j (through its diode): i = max(0, (E_j − V)/R_j), E_j = E_o(SOC) − v_ts − v_tl with the RC
  voltages held over the step and R_j = R_s(SOC) (Chen & Rincón-Mora, eq. 1–10);
- supercapacitor: i = (v_C − V)/ESR, either sign (it absorbs regeneration);
- fuel cell: i = min(i_pol(V), i_avail) ≥ 0 — the inverse polarization curve limited by the slowly
  responding available current (first-order lag);
- an over-voltage clamp (TVS, 34 V: above the fuel cell's 32 V no-load voltage, Table 5) that only conducts
  when regeneration has nowhere else to go (no SC connected, packs blocked by their diodes).

The load is the electronics (constant current) plus the two H-bridges, which draw the motors'
electrical power P_m = v_a·ī_a from the bus: i_load(V) = i_e + P_m / V (ideal PWM bridge, power
conserving; P_m < 0 during regeneration). The root is found by safeguarded Newton from the
previous step's voltage (the physical, high-voltage root); with only linear sources it converges
in two or three iterations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import Field

from common.config import StrictModel

FARADAY = 96485.33212  # C/mol
H2_MOLAR_MASS_G = 2.01588  # g/mol


# ---------------------------------------------------------------------------------- supercapacitor
class SupercapParams(StrictModel):
    """Thesis Table 6: 24 V, 3 F. ESR and leakage are not in the thesis (models.md "Supercapacitor")."""

    capacitance_f: float = Field(default=3.0, gt=0.0, description="Table 6")
    rated_v: float = Field(default=24.0, gt=0.0, description="Table 6")
    esr_ohm: float = Field(default=0.05, gt=0.0, description="models.md: typical order for a small module")
    leakage_ohm: float = Field(default=100e3, gt=0.0, description="0.24 mA at 24 V: typical module leakage")


class Supercap:
    """Ideal capacitor C in series with an ESR, a leakage resistor across C.

    Terminal: V = v_C − i·ESR (i > 0 delivering). State update over the step with the bus current i
    held: dv_C/dt = −i/C − v_C/(R_leak·C), integrated exactly (exponential for the leakage).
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
        return 0.5 * self.p.capacitance_f * self.v_c * self.v_c

    def step(self, current: float, dt: float) -> None:
        v0 = self.v_c
        v1 = v0 * self._decay - current * self._gain
        # leakage energy: v_C²/R_leak over the step (trapezoid; ≪ 1 mW anyway)
        self.leak_energy_j += 0.5 * (v0 * v0 + v1 * v1) / self.p.leakage_ohm * dt
        self.v_c = v1


# ------------------------------------------------------------------------------------- fuel cell
class FuelCellParams(StrictModel):
    """Aerostak 200 W PEM stack (thesis Table 5) with the Larminie–Dicks polarization (models.md).

    Per cell, j in A/cm²: V = V0 − B·ln((j + j_n)/1) − R·j − m·e^(n·j). The published fit (V0 0.83 V,
    B 0.014 V, R 0.24 Ω·cm², m 5.63e-6 V, n 11.42 cm²/A) is kept except R, which is calibrated so the
    curve passes through the datasheet's 21 V at 10 A (the published R gives ≈ 24 V), and the
    internal current density j_n, chosen so the no-load voltage is the datasheet's 32 V. Both are
    computed (``calibrated()``) rather than typed in, so the curve passes exactly through the points.
    """

    cells: int = Field(default=35, ge=1, description="Table 5")
    area_cm2: float = Field(default=16.8, gt=0.0, description="models.md")
    v0: float = Field(default=0.83, description="models.md published fit")
    b: float = Field(default=0.014, ge=0.0, description="models.md published fit")
    r_ohm_cm2: float | None = Field(default=None, description="None: calibrated to 21 V at 10 A")
    m: float = Field(default=5.63e-6, ge=0.0, description="models.md published fit")
    n: float = Field(default=11.42, ge=0.0, description="models.md published fit")
    jn: float | None = Field(default=None, description="None: calibrated to 32 V at no load")
    no_load_v: float = Field(default=32.0, gt=0.0, description="Table 5 datasheet")
    rated_a: float = Field(default=10.0, gt=0.0, description="Table 5: rated 10 A at 21 V")
    rated_v: float = Field(default=21.0, gt=0.0, description="Table 5")
    max_a: float = Field(default=14.0, gt=0.0,
                         description="end of the tabulated curve: 1.4 × rated, where the mass-transport term dominates")
    shutdown_v: float = Field(default=20.0, description="Table 5: low-voltage shutdown 20 V")
    tau_s: float = Field(default=3.0, gt=0.0, description="models.md: first-order lag of a few seconds")
    h2_tank_g: float = Field(default=50.0, gt=0.0, description="not in the thesis: a small composite cylinder")
    h2_initial_g: float | None = Field(default=None, description="None: full tank")

    def calibrated(self) -> tuple[float, float]:
        """(j_n, R) such that V(0) = no_load_v and V(rated_a) = rated_v."""
        jn = self.jn
        if jn is None:
            jn = math.exp((self.v0 - self.m - self.no_load_v / self.cells) / self.b) if self.b > 0 else 1e-3
        r = self.r_ohm_cm2
        if r is None:
            j = self.rated_a / self.area_cm2
            v_cell = self.rated_v / self.cells
            r = (self.v0 - self.b * math.log(j + jn) - self.m * math.exp(self.n * j) - v_cell) / j
        return jn, r


class FuelCell:
    """Stack voltage from the polarization curve; current lagged, diode-isolated, H2 consumed ∝ charge.

    Hydrogen: each cell consumes i/(2F) mol/s (Faraday), so the stack uses cells·i·M_H2/(2F) g/s.
    The stack shuts down (latched until its relay S4 is opened) below the 20 V low-voltage
    threshold (Table 5) or when the tank is empty (or on an injected hydrogen-out fault).
    For the bus solver the inverse curve i_pol(V) is tabulated on a 1 mV grid once (monotone,
    piecewise linear: < 1 mA interpolation error) so each step costs one table look-up.
    """

    GRID_DV = 0.001  # 1 mV table step: < 1 mA interpolation error on a curve of ≈ −1 A/V

    __slots__ = ("p", "jn", "r", "i_avail", "current", "h2_g", "running", "shutdown_reason",
                 "_alpha", "_table", "_v_lo", "_g_per_c", "ocv")

    def __init__(self, params: FuelCellParams, dt: float) -> None:
        self.p = params
        self.jn, self.r = params.calibrated()
        if self.r <= 0:
            raise ValueError("fuel_cell: calibrated ohmic term R ≤ 0: datasheet points inconsistent with the fit")
        self.i_avail = 0.0
        self.current = 0.0
        self.h2_g = params.h2_tank_g if params.h2_initial_g is None else params.h2_initial_g
        self.running = self.h2_g > 0.0
        self.shutdown_reason = "" if self.running else "hydrogen"
        self._alpha = 1.0 - math.exp(-dt / params.tau_s)
        self._g_per_c = params.cells * H2_MOLAR_MASS_G / (2.0 * FARADAY)
        self.ocv = self.voltage(0.0)
        self._v_lo = self.voltage(params.max_a)
        n = int((self.ocv - self._v_lo) / self.GRID_DV) + 2
        # invert on a dense current grid (build time only; V(i) is strictly decreasing)
        import numpy as np

        cur = np.linspace(0.0, params.max_a, 200_001)
        j = cur / params.area_cm2
        cell = params.v0 - params.b * np.log(j + self.jn) - self.r * j - params.m * np.exp(params.n * j)
        volt = params.cells * cell
        grid = self._v_lo + np.arange(n) * self.GRID_DV
        table = np.interp(grid, volt[::-1], cur[::-1]).tolist()
        self._table = table

    def voltage(self, current: float) -> float:
        """Stack terminal voltage at ``current`` A (Larminie–Dicks, per cell × cells)."""
        p = self.p
        j = max(current, 0.0) / p.area_cm2
        cell = p.v0 - p.b * math.log(j + self.jn) - self.r * j - p.m * math.exp(p.n * j)
        return p.cells * cell

    def current_at(self, v: float) -> tuple[float, float]:
        """(i_pol(V), di/dV) from the table (i = max_a below the table, 0 above the OCV)."""
        x = (v - self._v_lo) / self.GRID_DV
        if x <= 0.0:
            return self.p.max_a, 0.0
        k = int(x)
        t = self._table
        if k >= len(t) - 1:
            return 0.0, 0.0
        i0 = t[k]
        slope = (t[k + 1] - i0) / self.GRID_DV
        return i0 + (x - k) * (t[k + 1] - i0), slope

    @property
    def hydrogen_used_g(self) -> float:
        start = self.p.h2_tank_g if self.p.h2_initial_g is None else self.p.h2_initial_g
        return start - self.h2_g

    def step(self, current: float, bus_v: float, connected: bool, dt: float) -> None:
        """Advance the lag toward what the stack would deliver at the bus voltage; consume H2."""
        self.current = current
        if current > 0.0:
            self.h2_g -= self._g_per_c * current * dt
            if self.h2_g <= 0.0:
                self.h2_g = 0.0
                self.shut_down("hydrogen")
        if not self.running or not connected:
            self.i_avail += self._alpha * (0.0 - self.i_avail)
            return
        if current > 0.0 and bus_v < self.p.shutdown_v:
            self.shut_down("low_voltage")
            return
        target, _ = self.current_at(bus_v)
        self.i_avail += self._alpha * (target - self.i_avail)

    def shut_down(self, reason: str) -> None:
        self.running = False
        self.shutdown_reason = reason

    def restart(self) -> None:
        """Relay S4 re-closed after a low-voltage shutdown (an empty tank stays off)."""
        if not self.running and self.shutdown_reason == "low_voltage":
            self.running = True
            self.shutdown_reason = ""


# -------------------------------------------------------------------------------------- the bus
TVS_CLAMP_V = 34.0  # above the fuel cell's 32 V no-load (Table 5): only regeneration with no absorber reaches it
TVS_R_OHM = 0.05  # dynamic resistance of a 600 W-class TVS diode (order of magnitude): a hard clamp
BROWNOUT_V = 5.0  # MegaMoto minimum 5 V (Table 3): below it the electronics and bridges are off


@dataclass(slots=True)
class BusSolution:
    v: float
    pack_i: list[float]
    sc_i: float
    fc_i: float
    clamp_i: float
    load_i: float
    iterations: int
    brownout: bool


def solve_bus(
    pack_e: list[float], pack_r: list[float], pack_on: list[bool],
    sc_vc: float, sc_r: float, sc_on: bool,
    fc: FuelCell | None, fc_on: bool,
    load_a: float, motor_power_w: float, v_guess: float,
) -> BusSolution:
    """Bus voltage where the source currents sum to the load (see the module docstring).

    One or two packs (the robot has two). ``sc_r`` is the supercapacitor's series resistance as
    the solver sees it (``Supercap.r_eff``).
    """
    n = len(pack_e)
    if not 1 <= n <= 2 or len(pack_r) != n or len(pack_on) != n:
        raise ValueError("solve_bus: one or two packs (matching e, r, on lists)")
    e2, r2, on2 = (pack_e[1], pack_r[1], pack_on[1]) if n == 2 else (0.0, 1.0, False)
    v, i1, i2, sc_i, fc_i, clamp_i, load_i, it, brownout = solve_bus2(
        pack_e[0], pack_r[0], pack_on[0], e2, r2, on2, sc_vc, sc_r, sc_on, fc, fc_on, load_a, motor_power_w,
        v_guess)
    return BusSolution(v, [i1, i2][:n], sc_i, fc_i, clamp_i, load_i, it, brownout)


def solve_bus2(e1: float, r1: float, on1: bool, e2: float, r2: float, on2: bool,
               sc_vc: float, sc_r: float, sc_on: bool, fc: FuelCell | None, fc_on: bool,
               load_a: float, pm: float, v_guess: float) -> tuple:
    """Two-pack bus solve; returns (V, i_pack1, i_pack2, i_sc, i_fc, i_clamp, i_load, iterations, brownout).

    Safeguarded Newton on f(V) = Σ i_k(V) − i_e − P_m/V inside a shrinking bracket [lo, hi] with
    lo = the brown-out voltage; if the bracket collapses onto lo, the sources cannot hold the bus.
    """
    fc_use = fc is not None and fc_on and fc.running
    fc_cap = fc.i_avail if fc_use and fc is not None else 0.0
    v_hi = 0.0
    if on1 and e1 > v_hi:
        v_hi = e1
    if on2 and e2 > v_hi:
        v_hi = e2
    if sc_on and sc_vc > v_hi:
        v_hi = sc_vc
    if fc_use and fc is not None and fc.ocv > v_hi:
        v_hi = fc.ocv
    if v_hi <= BROWNOUT_V:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, True
    lo = BROWNOUT_V
    hi = (v_hi if v_hi > TVS_CLAMP_V else TVS_CLAMP_V) + 50.0  # f < 0 there: any regen is clamped below it
    v = v_guess if lo < v_guess < hi else v_hi
    if fc_use and fc is not None:
        table, v_lo_fc, dv, ntab, max_a = fc._table, fc._v_lo, fc.GRID_DV, len(fc._table) - 1, fc.p.max_a
    g1 = 1.0 / r1
    g2 = 1.0 / r2
    gsc = 1.0 / sc_r
    it = 0
    while it < 60:
        it += 1
        total = -load_a - pm / v
        slope = pm / (v * v)
        if on1 and e1 > v:
            total += (e1 - v) * g1
            slope -= g1
        if on2 and e2 > v:
            total += (e2 - v) * g2
            slope -= g2
        if sc_on:
            total += (sc_vc - v) * gsc
            slope -= gsc
        if fc_use:
            x = (v - v_lo_fc) / dv
            if x <= 0.0:
                ipol, dipol = max_a, 0.0
            else:
                k = int(x)
                if k >= ntab:
                    ipol, dipol = 0.0, 0.0
                else:
                    i0 = table[k]
                    d = table[k + 1] - i0
                    ipol, dipol = i0 + (x - k) * d, d / dv
            if ipol < fc_cap:
                total += ipol
                slope += dipol
            else:
                total += fc_cap
        if v > TVS_CLAMP_V:
            total -= (v - TVS_CLAMP_V) / TVS_R_OHM
            slope -= 1.0 / TVS_R_OHM
        if total > 0.0:
            lo = v
        else:
            hi = v
        if -1e-9 < total < 1e-9:
            break
        v_new = v - total / slope if slope < 0.0 else 0.5 * (lo + hi)
        if not (lo < v_new < hi):
            v_new = 0.5 * (lo + hi)
        if -1e-10 < v_new - v < 1e-10:
            v = v_new
            break
        v = v_new
    if hi - BROWNOUT_V < 1e-6:  # f < 0 down to the brown-out voltage: the bus collapses
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, it, True
    i1 = (e1 - v) * g1 if on1 and e1 > v else 0.0
    i2 = (e2 - v) * g2 if on2 and e2 > v else 0.0
    sc_i = (sc_vc - v) * gsc if sc_on else 0.0
    fc_i = 0.0
    if fc_use and fc is not None:
        fc_i = fc.current_at(v)[0]
        if fc_i > fc_cap:
            fc_i = fc_cap
    clamp_i = (v - TVS_CLAMP_V) / TVS_R_OHM if v > TVS_CLAMP_V else 0.0
    return v, i1, i2, sc_i, fc_i, clamp_i, load_a + pm / v, it, False
