"""Li-ion pack model (models.battery) against the published cell fit, circuit theory and its own batch API."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.battery import (
    CUTOFF_V,
    DEFAULT_PACK,
    LiIonPack,
    PackParams,
    cell_elements,
    cell_ocv,
    discharge_batch,
    quasi_static_voltage,
    soc_from_voltage,
)


def test_cell_elements_are_the_published_fit() -> None:
    """Thesis eq. 5–10 with the coefficients of the 850 mAh cell (Chen & Rincón-Mora 2006, docs/models.md)."""
    for soc in (0.05, 0.3, 0.6, 1.0):
        eo, rs, rts, cts, rtl, ctl = cell_elements(soc)
        assert rts == pytest.approx(0.3208 * math.exp(-29.14 * soc) + 0.04669, rel=1e-12)  # eq. 5
        assert rtl == pytest.approx(6.603 * math.exp(-155.2 * soc) + 0.04984, rel=1e-12)  # eq. 6
        assert cts == pytest.approx(-752.9 * math.exp(-13.51 * soc) + 703.6, rel=1e-12)  # eq. 7
        assert ctl == pytest.approx(-6056 * math.exp(-27.12 * soc) + 4475, rel=1e-12)  # eq. 8
        assert eo == pytest.approx(-1.031 * math.exp(-35 * soc) + 3.685 + 0.2156 * soc - 0.1178 * soc**2
                                   + 0.3201 * soc**3, rel=1e-12)  # eq. 9
        assert rs == pytest.approx(0.1562 * math.exp(-24.37 * soc) + 0.07446, rel=1e-12)  # eq. 10
        assert cell_ocv(soc) == eo
    # below the 2 % floor the capacitances stay positive (the fit's would be negative at 0 %)
    _, _, _, cts0, _, ctl0 = cell_elements(0.0)
    assert cts0 == pytest.approx(-752.9 * math.exp(-13.51 * 0.02) + 703.6) and cts0 > 0 and ctl0 > 0
    # one formula for floats and arrays: the batch gets the very same values
    socs = np.linspace(-0.1, 1.1, 25)
    arrays = cell_elements(socs)
    for k, soc in enumerate(socs):
        np.testing.assert_allclose([a[k] for a in arrays], cell_elements(float(soc)), rtol=1e-14)


def test_soc_from_voltage_inverts_the_pack_at_rest() -> None:
    # docs/models.md: full pack open circuit ≈ 24.6 V, 22.8 V at 50 %, 22.0 V at 10 %
    assert soc_from_voltage(22.8, 0.0) == pytest.approx(0.5, abs=0.03)
    assert soc_from_voltage(22.0, 0.0) == pytest.approx(0.10, abs=0.03)
    assert soc_from_voltage(25.5, 0.0) == 1.0
    assert soc_from_voltage(10.0, 0.0) == 0.0
    # the voltage model is the simulated pack's eq. 4 with its RC branches at rest
    for soc, i in ((0.6, 5.0), (0.2, 1.0), (0.9, 0.0)):
        assert quasi_static_voltage(soc, i) == pytest.approx(LiIonPack(soc0=soc).terminal_voltage(i), rel=1e-14)
    # under load the IR drop is compensated: the same SOC is found from the loaded voltage
    v_loaded = quasi_static_voltage(0.6, 5.0)
    assert v_loaded < quasi_static_voltage(0.6, 0.0)
    assert soc_from_voltage(v_loaded, 5.0) == pytest.approx(0.6, abs=1e-5)
    small = PackParams(capacity_ah=3.3)  # half the capacity: twice the pack resistance (docs/models.md scaling)
    drop_small = quasi_static_voltage(0.6, 0.0, small) - quasi_static_voltage(0.6, 1.0, small)
    assert drop_small == pytest.approx(2 * (quasi_static_voltage(0.6, 0.0) - quasi_static_voltage(0.6, 1.0)))


@pytest.mark.parametrize(("soc", "expected"), [(1.0, 24.6), (0.5, 22.8), (0.1, 22.0), (0.0, 15.9)])
def test_open_circuit_voltage_matches_the_documented_curve(soc: float, expected: float) -> None:
    pack = LiIonPack(soc0=soc)
    assert pack.ocv() == pytest.approx(expected, abs=0.06)
    assert pack.terminal_voltage(0.0) == pytest.approx(pack.ocv())


def test_step_response_is_the_rc_circuit() -> None:
    """Current step: instant drop I·R_s, settling to I·(R_s + R_ts + R_tl) (DC gain of Fig. 4)."""
    p = PackParams(capacity_ah=6.6)
    pack = LiIonPack(p, soc0=0.6)
    _, rs, rts, _, rtl, _ = cell_elements(0.6)
    i = 2.0
    v0 = pack.ocv()
    v1 = pack.step(i, 1e-6)
    assert v0 - v1 == pytest.approx(i * rs * p.r_scale, rel=1e-3)
    # hold the SOC nearly constant: tiny capacity drain over 2000 s is accounted by the OCV change
    for _ in range(2000):
        v = pack.step(i, 1.0)
    drop = pack.ocv() - v
    assert drop == pytest.approx(i * (rs + rts + rtl) * p.r_scale, rel=0.02)


def test_constant_current_runtime_matches_capacity() -> None:
    """1C (6.6 A) to the 18 V cutoff: the charge delivered is the 6.6 Ah less the few % below the knee."""
    dt = 0.01
    res = discharge_batch(np.full((1, 400_000), 6.6), dt, record=True)
    assert res.reached_cutoff[0]
    delivered_ah = 6.6 * res.end_step[0] * dt / 3600.0
    assert 0.95 * 6.6 < delivered_ah < 6.6
    assert res.voltages[0][-1] < CUTOFF_V <= res.voltages[0][-2]
    # capacity fade scales the runtime (same knee in SOC terms)
    faded = discharge_batch(np.full((1, 400_000), 6.6), dt, PackParams(capacity_fade=0.2), record=False)
    assert faded.end_step[0] / res.end_step[0] == pytest.approx(0.8, rel=0.01)


def test_exact_exponential_update_is_step_size_independent() -> None:
    """Exact RC update: Δ = 1 s and Δ = 0.01 s agree under a constant current (Euler at 1 s would not)."""
    fine, coarse = LiIonPack(soc0=0.8), LiIonPack(soc0=0.8)
    for _ in range(300):
        vc = coarse.step(5.0, 1.0)
        for _ in range(100):
            vf = fine.step(5.0, 0.01)
    assert vc == pytest.approx(vf, abs=2e-3)
    assert coarse.soc == pytest.approx(fine.soc, abs=1e-9)


def test_valid_to_end_of_discharge() -> None:
    """Past the SOC where the fitted capacitances turn negative the RC branches stay passive and bounded."""
    pack = LiIonPack(soc0=0.03)
    volts = [pack.step(3.0, 0.01) for _ in range(int(0.04 * DEFAULT_PACK.capacity_as / 3.0 / 0.01))]
    assert pack.soc == 0.0
    assert all(math.isfinite(v) for v in volts)
    _, rs, rts, _, rtl, _ = cell_elements(0.0)
    bound = 3.0 * (rts + rtl) * DEFAULT_PACK.r_scale
    assert 0.0 <= pack.x2 + pack.x3 <= bound + 1e-9
    assert volts[-1] < CUTOFF_V


def test_batch_equals_single_step_loop() -> None:
    rng = np.random.default_rng(7)
    n, steps = 4, 30_000
    currents = rng.uniform(0.0, 10.0, (n, steps))
    params = [PackParams(resistance_scale=1.0 + 0.1 * k, capacity_ah=6.6 - 1.5 * k) for k in range(n)]
    soc0 = np.array([1.0, 0.5, 0.2, 0.05])
    res = discharge_batch(currents, 0.01, params, soc0)
    # the same through a generator of uneven chunks
    def gen():
        k = 0
        while k < steps:
            size = int(rng.integers(50, 3000))
            yield currents[:, k : k + size]
            k += size
    res2 = discharge_batch(gen(), 0.01, params, soc0, record=True)
    for j in range(n):
        pack = LiIonPack(params[j], soc0=soc0[j])
        loop_v, loop_s = [], []
        for k in range(res.end_step[j]):
            loop_v.append(pack.step(currents[j, k], 0.01))
            loop_s.append(pack.soc_raw)
        np.testing.assert_allclose(res.voltages[j], loop_v, atol=1e-9)
        np.testing.assert_allclose(res.socs[j], loop_s, atol=1e-12)
        if res.reached_cutoff[j]:
            assert loop_v[-1] < CUTOFF_V and min(loop_v[:-1], default=99.0) >= CUTOFF_V or loop_s[-1] <= 0.0
        np.testing.assert_allclose(res2.voltages[j], res.voltages[j], atol=1e-9)
    np.testing.assert_array_equal(res2.end_step, res.end_step)
    # an endless zero-current tail never empties pack 0: max_steps bounds the run
    def endless():
        yield currents
        while True:
            yield np.zeros((n, 1000))
    res3 = discharge_batch(endless(), 0.01, params, soc0, record=False, max_steps=steps + 5000)
    np.testing.assert_array_equal(res3.end_step, np.where(res.reached_cutoff, res.end_step, steps + 5000))
    np.testing.assert_array_equal(res3.reached_cutoff, res.reached_cutoff)
    assert res.reached_cutoff[3] and not res.reached_cutoff[0]


def test_bad_input_is_a_one_line_error() -> None:
    with pytest.raises(ValueError, match="non-finite current"):
        discharge_batch(np.array([[1.0, float("nan")]]), 0.01)
    with pytest.raises(ValueError, match="2 PackParams for 1 profiles"):
        discharge_batch(np.ones((1, 5)), 0.01, [DEFAULT_PACK, DEFAULT_PACK])
    with pytest.raises(ValueError, match="soc0"):
        LiIonPack(soc0=1.5)
