"""The whole robot in one loop (services/stack/closedloop.py) and the lifetime experiment's pieces."""

from __future__ import annotations

import math

import pytest

from services.stack.closedloop import lifetime_h, run
from services.stack.lifetime import THESIS_LIFETIME_H, full_discharge


def test_eq83_lifetime():
    assert lifetime_h(-0.5) == 2.0 and math.isinf(lifetime_h(0.0))


@pytest.mark.slow
def test_battery_only_lifetime_near_table10_and_fuel_cell_extends_it():
    bat = run("battery", 240.0)
    fc = run("battery+fc", 240.0)
    life = lifetime_h(bat.soc_slope_per_h())
    # the simulator's load calibration (docs/sim.md): Table 10's 3.069 h ± 15 %
    assert abs(life - THESIS_LIFETIME_H["battery"]) / THESIS_LIFETIME_H["battery"] < 0.15, life
    assert fc.soc_slope_per_h() > bat.soc_slope_per_h()  # the fuel cell carries load: the pack drains slower
    assert fc.energy_wh["fuel_cell"] > 0.5 * sum(fc.energy_wh.values())
    # Coulomb counting (power manager, from the sensed currents) tracks the plant's true SOC
    assert abs(bat.trace.soc_cc["battery1"][-1] - bat.trace.soc_true["battery1"][-1]) < 0.01
    assert bat.distance_m > 130.0 and bat.min_bus_v > 18.0


@pytest.mark.slow
def test_full_discharge_switches_to_the_backup_make_before_break():
    r = full_discharge(max_hours=1.0, initial_soc={"battery1": 0.13, "battery2": 0.13})
    assert r.switch_t_s is not None, r.notes
    assert any(p == "battery1" and m == "ann" for _t, p, m in r.alarms)
    i = next(k for k, n in enumerate(r.notes) if "switch: ann collapse alarm" in n)
    # close the backup, then open the primary (make-before-break), then done
    assert "S1 battery1 + S2 battery2" in r.notes[i + 1] and "relays now S2 battery2" in r.notes[i + 2], r.notes
    assert r.min_bus_v > 18.0
    assert r.duration_s > r.switch_t_s + 60.0  # the backup carried the robot on
