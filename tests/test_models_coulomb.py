"""Charge bookkeeping (models.coulomb): thesis eq. 1 capacity, eq. 82 Coulomb counting, Faraday's hydrogen."""

from __future__ import annotations

import math

import pytest

from models import coulomb
from models.fuel_cell import FuelCell, FuelCellParams


# --- Coulomb counting (eq. 1, eq. 82) ---------------------------------------------------------
def test_capacity_eq1_and_constant_current_discharge():
    cc = coulomb.capacity_coulombs(6.6)  # thesis Table 4 pack
    assert cc == pytest.approx(23760.0)
    assert coulomb.capacity_coulombs(6.6, 0.9, 0.95) == pytest.approx(3600 * 6.6 * 0.9 * 0.95)
    counter = coulomb.CoulombCounter(cc, 1.0)
    for _ in range(36000):  # 3.3 A (C/2) for one hour at 100 ms steps
        counter.step(3.3, 0.1)
    assert counter.soc == pytest.approx(0.5, abs=1e-9)
    with pytest.raises(ValueError):
        coulomb.capacity_coulombs(0.0)


def test_coulomb_counter_with_irregular_steps_matches_exact_integral():
    cc = coulomb.capacity_coulombs(6.6)
    counter = coulomb.CoulombCounter(cc, 0.9)
    t, q = 0.0, 0.0
    for k in range(5000):
        dt = 0.005 + 0.01 * ((k * 7919) % 13) / 13  # 5…15 ms, deterministic jitter
        i = 2.0 + 1.5 * math.sin(0.37 * k)
        counter.step(i, dt)
        q += i * dt
        t += dt
    assert counter.soc == pytest.approx(0.9 - q / cc, abs=1e-12)
    counter.step(-1e6, 1.0)  # cannot exceed a full pack
    assert counter.soc == 1.0 and counter.saturations == 1


def test_hydrogen_matches_larminie_dicks_rule():
    # Larminie & Dicks, "Fuel Cell Systems Explained", eq. A2.8: m_H2 = 1.05e-8 · Pe / Vc kg/s,
    # with Pe = N·Vc·I for a stack of N cells: 35 cells (Table 5) at 10 A for one hour.
    expected_g = 1.05e-8 * 35 * 10.0 * 3600 * 1000
    assert coulomb.hydrogen_grams(10.0, 3600.0, 35) == pytest.approx(expected_g, rel=0.01)  # 1.05e-8 rounded
    assert coulomb.hydrogen_grams(-1.0, 10.0, 35) == 0.0  # a diode-isolated stack cannot run backwards


def test_soc_after_is_eq82_summed_and_works_on_arrays():
    np = pytest.importorskip("numpy")
    cc = coulomb.capacity_coulombs(6.6)
    currents = np.array([1.0, 2.0, 3.0, -0.5])
    q = np.cumsum(currents) * 0.01
    soc = coulomb.soc_after(np.full(4, 0.8), q, cc)
    step = 0.8
    for k, i in enumerate(currents):
        step = coulomb.soc_step(step, float(i), 0.01, cc)
        assert soc[k] == pytest.approx(step, abs=1e-15)


def test_fuel_cell_and_power_manager_use_the_same_faraday_rate():
    # 96485.33212 C/mol (CODATA 2018), 2 electrons per H2, 2.01588 g/mol: 10.446 µg per coulomb per cell
    assert coulomb.hydrogen_g_per_coulomb(1) == pytest.approx(2.01588 / (2 * 96485.33212), rel=1e-12)
    fc = FuelCell(FuelCellParams(system={"startup_s": 0.0, "short_circuit_s": 0.0, "purge_loss_fraction": 0.0,
                                         "controller_w": 0.0, "fan_w": 0.0}), 0.01)
    fc.i_avail = 5.0
    start = fc.h2_g
    for _ in range(100):
        fc.step(5.0, 28.0, True, 0.01)
    assert start - fc.h2_g == pytest.approx(coulomb.hydrogen_grams(5.0, 1.0, 35), rel=1e-12)


def test_account_splits_energy_by_window_and_keeps_the_net():
    acc = coulomb.Account()
    for k in range(1000):  # 10 s at 100 Hz: 5 s delivering 2 A at 24 V, then 5 s absorbing 1 A
        acc.add(24.0, 2.0 if k < 500 else -1.0, 0.01)
    assert acc.charge_ah == pytest.approx((2.0 * 5 - 1.0 * 5) / 3600)
    assert acc.out_wh == pytest.approx(24 * 2 * 5 / 3600)
    assert acc.in_wh == pytest.approx(24 * 1 * 5 / 3600)
    noisy = coulomb.Account()
    for k in range(1000):  # zero-mean sensor noise around 0 A is not rectified into energy both ways
        noisy.add(24.0, 0.05 * math.sin(2 * math.pi * 7 * k / 50), 0.01)
    assert noisy.out_wh < 1e-6 and noisy.in_wh < 1e-6
