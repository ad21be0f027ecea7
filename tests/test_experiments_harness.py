"""The one closed-loop harness (experiments/harness.py) and the load calibration that runs on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments.calibration import TARGET_A, default_mission_path, drive, drive_with_motion
from experiments.harness import MotionDriver, run, run_mission, speed_loop
from models.motor import MotorParams
from models.robot import ENCODER_COUNTS_PER_REV as COUNTS_PER_REV
from services.motion import mission
from services.motion.config import MotionSection
from services.sim.plant import Plant, PlantConfig

LINE = mission.Mission("line", np.array([[0.0, 0.0], [6.0, 0.0]]), 0.6)


class ConstantVolts:
    """An open loop: the same voltage every step (``gpc.Gpc``'s call signature)."""

    def __init__(self, u: float) -> None:
        self.u = u

    def step(self, r: float, y: float) -> float:
        return self.u


def test_speed_loop_reaches_the_motor_dc_gain_and_counts_like_an_encoder():
    p = MotorParams.robot()
    r = speed_loop(p, ConstantVolts(12.0), np.zeros(600))
    # steady state of eq. 11–12: ω = K_t·v / (R_a·B_m + K_b·K_t)
    assert r["y"][-1] == pytest.approx(12.0 * p.dc_gain(), rel=1e-3)
    per_count = 2 * math.pi / COUNTS_PER_REV / 0.01
    counts = r["z"] / per_count
    assert np.allclose(counts, np.round(counts), atol=1e-9)  # whole counts per Δ
    # the counts add up to the wheel angle (trapezoid of the true speed), within one count
    angle = np.sum(0.5 * (r["y"][1:] + r["y"][:-1])) * 0.01
    assert abs(np.sum(r["z"][1:]) * 0.01 - angle) <= 2 * math.pi / COUNTS_PER_REV + 1e-9


def test_closed_loop_energy_agrees_with_the_plants_ledger():
    plant = Plant(PlantConfig(sources="battery+sc"))
    res = run(plant, MotionDriver(MotionSection(), LINE, plant), duration_s=30.0)
    assert res.end_reason == "done"
    tot, led = res.totals, plant.ledger
    # what the bridges took, drawn minus regenerated, is the ledger's motor energy
    assert tot.motor_drawn_j - tot.motor_regen_j == pytest.approx(led.motors_j, rel=1e-9)
    # bus energy = electronics + bridges + clamp, and the sources delivered it
    assert tot.bus_j == pytest.approx(led.loads_j, rel=1e-3)
    assert sum(tot.energy_wh.values()) * 3600.0 == pytest.approx(led.loads_j + led.diode_j, rel=0.01)
    assert tot.distance_m == pytest.approx(6.0, abs=0.6)
    assert res.trace["t_s"][-1] == pytest.approx(tot.seconds)


def test_run_mission_is_deterministic_per_seed_and_noise_reaches_the_controller():
    a = run_mission(MotionSection(), LINE, encoder_noise_rad_s=1.0, seed=3)
    b = run_mission(MotionSection(), LINE, encoder_noise_rad_s=1.0, seed=3)
    c = run_mission(MotionSection(), LINE, encoder_noise_rad_s=1.0, seed=4)
    assert a.trace == b.trace and a.totals == b.totals
    assert a.trace["right_meas"] != c.trace["right_meas"]
    meas, true = np.array(a.trace["right_meas"]), np.array(a.trace["right_true"])
    # σ 1 rad/s of noise on top of the encoder's ±1 count (0.15 rad/s) quantisation
    assert np.std(meas - true) == pytest.approx(1.0, rel=0.25)


def test_battery_only_mission_draws_the_table10_current():
    # Table 10: 3.069 h from 6.6 Ah → 2.15 A; accepted 3.07 h ± 15 %
    plant = Plant(PlantConfig(sources="battery"))
    res = drive(plant, default_mission_path(), laps=1.0)
    assert res.distance_m == pytest.approx(111.0, rel=0.05)  # one lap of the 40 m × 20 m loop (4 m corners)
    assert res.seconds == pytest.approx(res.distance_m / 0.6, rel=0.05)
    assert res.mean_pack_a == pytest.approx(TARGET_A, rel=0.15)
    assert res.lifetime_h == pytest.approx(3.069, rel=0.15)


def test_battery_only_mission_under_the_motion_controller_meets_table10():
    # the stack's own GPC + KF + IOSFL closing the loop through the simulated encoders and GPS
    res = drive_with_motion(Plant(PlantConfig(sources="battery")))
    assert res.distance_m == pytest.approx(111.0, rel=0.05)
    assert res.lifetime_h == pytest.approx(3.069, rel=0.15)
    # wheel loops designed on the body's inertia: no more current than the independent pure-pursuit
    # driver (steady-state feed-forward on the true pose) plus 10 %
    ref = drive(Plant(PlantConfig(sources="battery")), default_mission_path(), laps=1.0)
    assert ref.mean_pack_a < res.mean_pack_a < 1.10 * ref.mean_pack_a
