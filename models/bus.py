"""The passive-parallel bus: diodes, over-voltage clamp, brown-out and the bus-voltage solver (thesis §4.4, Fig. 43).

Topology (docs/models.md "Power topology"): battery 1 (S1, D1), battery 2 (S2, D2), supercapacitor
(S3) and fuel cell (S4, diode-isolated) all sit directly on one bus; there is no converter. Each
step the bus voltage V is the root of

    f(V) = Σ_k i_k(V) − i_load(V) = 0

with every source current i_k(V) non-increasing in V:

- pack j through its Schottky diode D_j: the i ≥ 0 with E_j − R_j·i − V_F(i) = V, E_j = E_o(SOC) −
  v_ts − v_tl with the RC voltages held over the step, R_j = R_s(SOC) (``models.battery``, eq. 4)
  and V_F the diode's forward voltage (``models.diode``; with ideal diodes i = max(0, (E_j − V)/R_j));
- supercapacitor: i = (v_C − V)/R_eff, either sign (it absorbs regeneration; ``models.supercap``);
- fuel cell: i = min(i_pol(V), i_avail) − i_aux ≥ 0 — the inverse polarization curve limited by
  the slowly responding available current, less what its controller and fan take
  (``models.fuel_cell``), and only while the system is on the bus (started, not shorted);
- an over-voltage clamp (TVS, 34 V: above the fuel cell's 32 V no-load voltage, Table 5) that only
  conducts when regeneration has nowhere else to go (no SC connected, packs blocked by their diodes).

The load is the electronics (constant current) plus the two H-bridges, which draw the motors'
electrical power P_m = v_a·ī_a from the bus: i_load(V) = i_e + P_m / V (ideal PWM bridge, power
conserving; P_m < 0 during regeneration). The root is found by safeguarded Newton from the
previous step's voltage (the physical, high-voltage root); with only linear sources it converges
in two or three iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

from models.diode import DiodePair, pack_current
from models.fuel_cell import FuelCell

TVS_CLAMP_V = 34.0  # above the fuel cell's 32 V no-load (Table 5): only regeneration with no absorber reaches it
TVS_R_OHM = 0.05  # dynamic resistance of a 600 W-class TVS diode (order of magnitude): a hard clamp
BROWNOUT_V = 5.0  # MegaMoto minimum supply 5 V (thesis Table 3): below it the electronics and bridges are off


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
    load_a: float, motor_power_w: float, v_guess: float, diodes: DiodePair | None = None,
) -> BusSolution:
    """Bus voltage where the source currents sum to the load (see the module docstring).

    One or two packs (the robot has two). ``sc_r`` is the supercapacitor's series resistance as
    the solver sees it (``Supercap.r_eff``); ``diodes`` None: ideal D1/D2.
    """
    n = len(pack_e)
    if not 1 <= n <= 2 or len(pack_r) != n or len(pack_on) != n:
        raise ValueError("solve_bus: one or two packs (matching e, r, on lists)")
    e2, r2, on2 = (pack_e[1], pack_r[1], pack_on[1]) if n == 2 else (0.0, 1.0, False)
    v, i1, i2, sc_i, fc_i, clamp_i, load_i, it, brownout = solve_bus2(
        pack_e[0], pack_r[0], pack_on[0], e2, r2, on2, sc_vc, sc_r, sc_on, fc, fc_on, load_a, motor_power_w,
        v_guess, diodes)
    return BusSolution(v, [i1, i2][:n], sc_i, fc_i, clamp_i, load_i, it, brownout)


def solve_bus2(e1: float, r1: float, on1: bool, e2: float, r2: float, on2: bool,
               sc_vc: float, sc_r: float, sc_on: bool, fc: FuelCell | None, fc_on: bool,
               load_a: float, pm: float, v_guess: float, diodes: DiodePair | None = None
               ) -> tuple[float, float, float, float, float, float, float, int, bool]:
    """Two-pack bus solve; returns (V, i_pack1, i_pack2, i_sc, i_fc, i_clamp, i_load, iterations, brownout).

    Safeguarded Newton on f(V) = Σ i_k(V) − i_e − P_m/V inside a shrinking bracket [lo, hi] with
    lo = the brown-out voltage; if the bracket collapses onto lo, the sources cannot hold the bus.
    With Schottky ``diodes`` each conducting pack's current comes from ``models.diode.pack_current``
    (Newton on the junction voltage, warm-started from the previous step, kept in ``diodes.w``).
    """
    fcr = fc if fc is not None and fc_on and fc.on_bus else None  # the stack, if it takes part
    fc_cap = fcr.i_avail if fcr is not None else 0.0
    fc_aux = fcr.aux_a if fcr is not None else 0.0
    schottky = diodes is not None and not diodes.ideal
    da = dis = 0.0
    w1 = w2 = 0.0
    rd1 = r1
    rd2 = r2
    if schottky and diodes is not None:
        da, dis = diodes.a, diodes.i_s
        w1, w2 = diodes.w1, diodes.w2
        rd1 = r1 + diodes.r_d
        rd2 = r2 + diodes.r_d
    v_hi = 0.0
    if on1 and e1 > v_hi:
        v_hi = e1
    if on2 and e2 > v_hi:
        v_hi = e2
    if sc_on and sc_vc > v_hi:
        v_hi = sc_vc
    if fcr is not None and fcr.ocv > v_hi:
        v_hi = fcr.ocv
    if v_hi <= BROWNOUT_V:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, True
    lo = BROWNOUT_V
    hi = (v_hi if v_hi > TVS_CLAMP_V else TVS_CLAMP_V) + 50.0  # f < 0 there: any regen is clamped below it
    v = v_guess if lo < v_guess < hi else v_hi
    g1 = 1.0 / r1
    g2 = 1.0 / r2
    gsc = 1.0 / sc_r
    it = 0
    while it < 60:
        it += 1
        total = -load_a - pm / v
        slope = pm / (v * v)
        if on1 and e1 > v:
            if schottky:
                ik, dk, w1 = pack_current(e1 - v, rd1, da, dis, w1)
                total += ik
                slope += dk
            else:
                total += (e1 - v) * g1
                slope -= g1
        if on2 and e2 > v:
            if schottky:
                ik, dk, w2 = pack_current(e2 - v, rd2, da, dis, w2)
                total += ik
                slope += dk
            else:
                total += (e2 - v) * g2
                slope -= g2
        if sc_on:
            total += (sc_vc - v) * gsc
            slope -= gsc
        if fcr is not None:
            ipol, dipol = fcr.current_at(v)  # the inverse polarization curve (models.fuel_cell, eq. M2)
            if ipol < fc_cap:
                if ipol > fc_aux:
                    total += ipol - fc_aux
                    slope += dipol
            elif fc_cap > fc_aux:
                total += fc_cap - fc_aux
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
    if schottky and diodes is not None:
        i1 = i2 = 0.0
        if on1 and e1 > v:
            i1, _d, w1 = pack_current(e1 - v, rd1, da, dis, w1)
            diodes.w1 = w1
        if on2 and e2 > v:
            i2, _d, w2 = pack_current(e2 - v, rd2, da, dis, w2)
            diodes.w2 = w2
    else:
        i1 = (e1 - v) * g1 if on1 and e1 > v else 0.0
        i2 = (e2 - v) * g2 if on2 and e2 > v else 0.0
    sc_i = (sc_vc - v) * gsc if sc_on else 0.0
    fc_i = 0.0
    if fcr is not None:  # as FuelCell.bus_current_at, without a second call
        fc_i = fcr.current_at(v)[0]
        if fc_i > fc_cap:
            fc_i = fc_cap
        fc_i -= fc_aux
        if fc_i < 0.0:
            fc_i = 0.0
    clamp_i = (v - TVS_CLAMP_V) / TVS_R_OHM if v > TVS_CLAMP_V else 0.0
    return v, i1, i2, sc_i, fc_i, clamp_i, load_a + pm / v, it, False
