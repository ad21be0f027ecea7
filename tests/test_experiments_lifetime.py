"""The lifetime experiment (experiments/lifetime.py): the whole robot in the harness over long horizons."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from common import cli
from experiments.lifetime import THESIS_LIFETIME_H, THESIS_SLOPE_PER_MIN, drive, full_discharge, lifetime_h

TABLE10 = Path(__file__).parent / "data" / "reference" / "thesis-table10-lifetime.csv"


def test_eq83_lifetime():
    assert lifetime_h(-0.5) == 2.0 and math.isinf(lifetime_h(0.0))


def test_thesis_figures_are_table10():
    names = {"battery": "battery", "battery+supercap": "battery+sc", "battery+fuel_cell": "battery+fc",
             "battery+supercap+fuel_cell": "battery+sc+fc"}
    with TABLE10.open() as f:
        rows = {names[r["configuration"]]: r for r in csv.DictReader(f)}
    assert set(rows) == set(THESIS_LIFETIME_H)
    for name, r in rows.items():
        assert THESIS_LIFETIME_H[name] == float(r["battery_lifetime_h"])
        assert THESIS_SLOPE_PER_MIN[name] == float(r["soc_slope_per_hour"])  # the CSV's "per hour" is per minute


def test_battery_only_lifetime_near_table10_and_fuel_cell_extends_it():
    bat = drive("battery", 240.0)
    fc = drive("battery+fc", 240.0)
    slope = bat.soc_slope_per_h()
    # the eq. 83 slope is the least-squares line through the Coulomb-counted SOC (numpy as the oracle)
    t_h = np.asarray(bat.result.trace["t_s"]) / 3600.0
    assert slope == pytest.approx(np.polyfit(t_h, bat.result.trace["soc_cc_battery1"], 1)[0], rel=1e-9)
    life = lifetime_h(slope)
    # the simulator's load calibration (docs/sim.md): Table 10's 3.069 h ± 15 %
    assert abs(life - THESIS_LIFETIME_H["battery"]) / THESIS_LIFETIME_H["battery"] < 0.15, life
    assert fc.soc_slope_per_h() > slope  # the fuel cell carries load: the pack drains slower
    energy = fc.result.totals.energy_wh
    assert energy["fuel_cell"] > 0.5 * sum(energy.values())
    # Coulomb counting (power manager, from the sensed currents) tracks the plant's true SOC
    tr = bat.result.trace
    assert abs(tr["soc_cc_battery1"][-1] - tr["soc_battery1"][-1]) < 0.01
    assert bat.result.totals.distance_m > 130.0 and bat.result.totals.min_bus_v > 18.0


def test_full_discharge_switches_to_the_backup_make_before_break():
    r = full_discharge(max_hours=1.0, initial_soc={"battery1": 0.13, "battery2": 0.13})
    power, res = r.power, r.result
    assert power.switch_t_s is not None, power.notes
    assert any(p == "battery1" and m == "ann" for _t, p, m in power.alarms)
    i = next(k for k, n in enumerate(power.notes) if "switch: ann collapse alarm" in n)
    # close the backup, then open the primary (make-before-break), then done
    assert "S1 battery1 + S2 battery2" in power.notes[i + 1] and "relays now S2 battery2" in power.notes[i + 2], \
        power.notes
    assert res.totals.min_bus_v > 18.0
    assert res.totals.seconds > power.switch_t_s + 60.0  # the backup carried the robot on
    # the primary's true SOC at the switch: below where it started, and it stays put once it is open
    assert 0.0 < power.switch_soc < 0.13
    t = np.asarray(res.trace["t_s"])
    after = np.asarray(res.trace["soc_battery1"])[t > power.switch_t_s + 10.0]
    assert after.size and np.all(np.abs(after - power.switch_soc) < 1e-4)
    assert res.end_soc[0] == pytest.approx(power.switch_soc, abs=1e-4)
    assert res.end_soc[1] < 0.13 - 0.02  # the backup did the driving after the switch


@pytest.mark.long
@pytest.mark.slow
def test_lifetime_cli_json_reports_the_true_soc_at_the_switch_and_the_end(tmp_path, capsys):
    assert cli.main(["experiment", "lifetime", "--duration", "60", "--max-hours", "1", "--initial-soc",
                     "battery1=0.13", "--initial-soc", "battery2=0.13", "--out", str(tmp_path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"battery", "battery+sc", "battery+fc", "battery+sc+fc", "backup_extra_h", "duration_s"} <= set(res)
    for name in ("battery", "battery+sc", "battery+fc", "battery+sc+fc"):  # today's keys and the endurance ones
        r = res[name]
        assert {"lifetime_h", "soc_slope_per_h", "thesis_lifetime_h", "distance_m", "energy_wh", "min_bus_v",
                "endurance_h", "h2_g_per_h", "distance_to_empty_m"} <= set(r), name
        assert r["endurance_h"] is not None and 0.0 < r["endurance_h"] < 1e4 and r["distance_to_empty_m"] > 0.0
        assert (r["h2_g_per_h"] > 0.0) == ("fc" in name)
    # the stack outlasts the packs: with the hydrogen the robot drives far longer
    assert res["battery+fc"]["endurance_h"] > 5 * res["battery"]["endurance_h"]
    fd = res["full_discharge"]
    assert {"switch_h", "switch_soc", "end_h", "end_soc", "end_reason", "alarms", "min_bus_v", "distance_m"} <= set(fd)
    assert 0.0 < fd["switch_soc"] < 0.13
    assert set(fd["end_soc"]) == {"battery1", "battery2"}
    assert fd["end_soc"]["battery1"] == pytest.approx(fd["switch_soc"], abs=1e-3)
    assert res["backup_extra_h"] == pytest.approx(fd["end_h"] - fd["switch_h"], abs=2e-3)
    assert json.loads((tmp_path / "lifetime.json").read_text()) == res
    for f in ("lifetime.md", "lifetime.csv", "fig83_soc.png", "fig84_lifetime.png", "full_discharge.png"):
        assert (tmp_path / f).stat().st_size > 100, f


def test_lifetime_cli_rejects_a_bad_initial_soc_in_one_line(tmp_path, capsys):
    for bad in ("battery3=0.5", "battery1=1.5", "battery1"):
        assert cli.main(["experiment", "lifetime", "--initial-soc", bad, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and bad in err and "--initial-soc" in err
