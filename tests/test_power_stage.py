"""The power stage in the whole plant: fuel-cell start-up, short circuits and running dry; supercapacitor
rating; current-sensor errors; `hpr config check`'s warning; endurance and the offset study's slopes."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
import pytest

from common import cli
from experiments.cli import LifetimeProgress
from experiments.harness import RunResult, Totals
from experiments.lifetime import OFFSET_STUDY_LOAD_SCALE, DriveRun, drive, endurance_h, plant_config
from experiments.report import text_table
from models.supercap import ageing_factor
from services.sim.plant import FAULT_BIT_FC_OFF, Plant, PlantConfig

TABLE10 = Path(__file__).parent / "data" / "reference" / "thesis-table10-lifetime.csv"
ROOT = Path(__file__).resolve().parents[1]


def test_battery_carries_the_start_up_then_the_stack_takes_over_with_short_gaps():
    plant = Plant(PlantConfig(sources="battery+fc"))
    outs = [plant.step(10.0, 10.0) for _ in range(6000)]  # 60 s: 30 s start-up, then the stack
    start = [o for o in outs if o.t_s < 29.9]
    assert all(o.fc_i == 0.0 for o in start) and min(o.pack_i[0] for o in start) > 1.0
    running = [o for o in outs if o.t_s > 35.0]
    on = [o for o in running if o.fc_i > 0.0]
    gaps = [o for o in running if o.fc_i == 0.0]
    # the stack holds the bus above the pack (its diode blocks); the 100 ms shorts every 10 s hand it back
    fc = plant.fuel_cell
    assert fc.short_circuits == 3 and len(gaps) == 10 * fc.short_circuits  # 100 ms every 10 s from 30 s on
    assert np.mean([o.pack_i[0] for o in on]) < 0.05
    assert all(o.pack_i[0] > 1.0 for o in gaps)
    assert fc.purges == 3


def test_empty_cylinder_stops_the_stack_and_the_packs_take_over():
    pc = PlantConfig(sources="battery+fc", fuel_cell={"hydrogen": {"capacity_g": 0.05}, "system": {"startup_s": 5.0}})
    plant = Plant(pc)
    outs = [plant.step(10.0, 10.0) for _ in range(12_000)]
    fc = plant.fuel_cell
    assert not fc.running and fc.shutdown_reason == "hydrogen"
    dry = next(k for k, o in enumerate(outs) if o.faults & FAULT_BIT_FC_OFF)
    # the step that empties the cylinder still delivered; from the next one on the stack is off
    assert any(o.fc_i > 0 for o in outs[:dry]) and all(o.fc_i == 0.0 for o in outs[dry + 1:])
    assert all(o.pack_i[0] > 1.0 and not o.brownout for o in outs[dry + 1:])  # the pack carries the robot on
    assert fc.pressure_bar < fc.sys.min_h2_bar


def test_supercap_over_voltage_events_and_damage_with_the_fuel_cell():
    plant = Plant(PlantConfig(sources="battery+sc+fc"))
    sc = plant.supercap
    damage = 0.0
    for _ in range(6000):
        plant.step(8.0, 8.0)
        damage += ageing_factor(sc.v_c, 24.0, 9, 0.1) * plant.dt / (1000.0 * 3600.0)
    assert sc.over_voltage_events >= 1 and sc.over_voltage_s > 20.0 and sc.max_v > 26.0
    assert sc.damage == pytest.approx(damage, rel=1e-6)
    assert ageing_factor(24.9, 24.0, 9, 0.1) == pytest.approx(2.0)  # life halves per 0.1 V per cell
    # the documented alternative: two modules in series with balancing, rated 48 V
    safe = Plant(PlantConfig(sources="battery+sc+fc", supercap={"topology": "series2"}))
    assert (safe.supercap.c, safe.supercap.rated_v, safe.supercap.esr) == (1.5, 48.0, 0.1)
    for _ in range(6000):
        safe.step(8.0, 8.0)
    assert safe.supercap.over_voltage_events == 0 and safe.supercap.damage == 0.0


def _config(tmp_path: Path, extra: str) -> Path:
    text = (ROOT / "deploy" / "robot.toml").read_text()
    text = text.replace('sources = "battery"                 #', 'sources = "battery+sc+fc"           #')
    path = tmp_path / "robot.toml"
    path.write_text(text.replace('topology = "single"', f'topology = "{extra}"'))
    return path


def test_config_check_warns_when_the_fuel_cell_overvolts_the_supercap(tmp_path, capsys):
    assert cli.main(["config", "check", str(_config(tmp_path, "single"))]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warning" in err[0] and "sim.plant.supercap" in err[0] and "32 V" in err[0] \
        and "series2" in err[0], err
    assert cli.main(["config", "check", str(_config(tmp_path, "series2"))]) == 0
    assert capsys.readouterr().err == ""
    assert cli.main(["config", "check", str(ROOT / "deploy" / "robot.toml")]) == 0  # battery only: no warning
    assert capsys.readouterr().err == ""


def test_current_sensor_offset_and_gain_error_per_channel():
    pc = PlantConfig(sources="battery", sensors={"current_errors": {"battery1_i": {"offset_a": 0.4, "gain_error": 0.05},
                                                                     "battery2_i": {"offset_a": -0.4}}})
    plant = Plant(pc)
    outs = [plant.step(12.0, 12.0) for _ in range(1500)]
    late = outs[500:]
    true = np.array([o.pack_i[0] for o in late])
    sensed = np.array([o.sensed_i[0] for o in late])
    # reading = 1.05·I + 0.4 A, within the 10-bit quantisation (0.156 A per count) averaged over noise
    assert np.mean(sensed - (1.05 * true + 0.4)) == pytest.approx(0.0, abs=0.03)
    assert np.mean([o.sensed_i[1] for o in late]) == pytest.approx(-0.4, abs=0.03)  # the idle backup
    assert np.mean([o.sensed_i[2] for o in late]) == pytest.approx(0.0, abs=0.03)  # other channels untouched


def _run(trace: dict[str, list[float]], seconds: float, end_soc: tuple[float, float], h2_used: float = 0.0,
         h2_usable: float = 0.0, sources: str = "battery") -> DriveRun:
    tot = Totals(seconds=seconds)
    return DriveRun(sources, RunResult(tot, trace, "duration", end_soc), None, h2_used_g=h2_used,
                    h2_usable_g=h2_usable)


def test_endurance_is_the_hydrogen_phase_then_the_packs():
    t = [float(k) * 60.0 for k in range(61)]  # one hour
    bat = _run({"t_s": t, "soc_battery1": [1.0 - 0.3 * x / 3600 for x in t]}, 3600.0, (0.7, 1.0))
    fc = _run({"t_s": t, "soc_battery1": [1.0 - 0.01 * x / 3600 for x in t],
               "h2_g": [50.0 - 3.0 * x / 3600 for x in t]}, 3600.0, (0.99, 1.0),
              h2_used=3.0, h2_usable=45.0, sources="battery+fc")
    # packs only: a budget of 1.8 SOC at 0.3 /h (× 1.1 for the drain growing late in the discharge)
    hours, limit = endurance_h(bat, bat, 1.8, 1.1)
    assert hours == pytest.approx(1.8 / 0.33) and limit == "packs"
    # 45 g at 3 g/h = 15 h, the packs giving 0.011 /h meanwhile, then the rest at 0.33 /h
    hours, limit = endurance_h(fc, bat, 1.8, 1.1)
    assert hours == pytest.approx(15.0 + (1.8 - 0.011 * 15.0) / 0.33) and limit == "hydrogen, then packs"
    assert math.isfinite(hours)


def test_text_table_aligns_and_progress_names_the_configuration():
    table = text_table(["configuration", "h"], [["battery", "3.07"], ["battery+sc+fc", "12.5"]])
    lines = table.splitlines()
    assert len({len(line) for line in lines}) == 1 and lines[2].endswith(" 3.07") and lines[3].endswith("12.5")
    buf = io.StringIO()
    bar = LifetimeProgress(buf)
    bar("battery+fc", 600.0, 1200.0, 0.99)
    bar("full discharge", 3600.0, 43200.0, 0.5)
    out = buf.getvalue()
    assert "battery+fc" in out and "50 %" in out and "full discharge" in out and "1.00 h" in out


def _table10() -> dict[str, float]:
    names = {"battery": "battery", "battery+supercap": "battery+sc", "battery+fuel_cell": "battery+fc",
             "battery+supercap+fuel_cell": "battery+sc+fc"}
    with TABLE10.open() as f:  # its "soc_slope_per_hour" column is per minute (models/lifetime.py)
        return {names[r["configuration"]]: float(r["soc_slope_per_hour"]) for r in csv.DictReader(f)}


@pytest.mark.parametrize(("sources", "seconds"), [("battery", 90.0), ("battery+sc", 90.0), ("battery+fc", 100.0),
                                                  ("battery+sc+fc", 100.0)])
def test_offset_study_slopes_within_15_percent_of_table10(sources, seconds):
    """A shortened offset study: with 0.4 A on the primary's sensor and the re-calibrated load, the
    Coulomb-counted slope after the stack's start-up is Table 10's ± 15 %; and the offset accounts
    for the difference to the true slope exactly as I_offset / C_c (the counter's physics)."""
    r = drive(sources, seconds, plant_config=plant_config(0.4, OFFSET_STUDY_LOAD_SCALE))
    tr = r.result.trace
    t = np.asarray(tr["t_s"])
    keep = t >= r.steady_from_s + 5.0
    cc = -np.polyfit(t[keep] / 60.0, np.asarray(tr["soc_cc_battery1"])[keep], 1)[0]
    true = -np.polyfit(t[keep] / 60.0, np.asarray(tr["soc_battery1"])[keep], 1)[0]
    assert cc - true == pytest.approx(0.4 * 60.0 / (6.6 * 3600.0), rel=0.1)
    want = _table10()[sources]
    assert abs(cc - want) / want < 0.15, (cc, want)
