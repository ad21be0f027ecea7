"""PMDC motor (eq. 11–14, 78–80): thesis Tables 9/13, DC gain, Tustin coefficients (docs/models.md), ZOH exactness."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from models.motor import MotorParams, PMDCMotor

MOTORS = Path(__file__).resolve().parent / "data" / "reference" / "thesis-motor-parameters.csv"


def test_parameter_sets_are_thesis_tables_9_and_13():
    with MOTORS.open() as f:
        rows = {r["motor"]: r for r in csv.DictReader(f)}
    for name, params in (("robot", MotorParams.table13()), ("dspace_modified", MotorParams.bench())):
        r = rows[name]
        assert (params.R_a, params.K_b, params.K_t, params.L_a, params.B_m, params.J_eq) == pytest.approx(
            (float(r["R_a_ohm"]), float(r["K_b"]), float(r["K_t_Nm_per_A"]), float(r["L_a_H"]), float(r["B_m"]),
             float(r["J_eq"])), rel=1e-12)


def test_robot_dc_gain_matches_models_md():
    # docs/models.md: "DC gain ≈ 0.81 rad/s per V, so 24 V gives ≈ 19.5 rad/s"
    p = MotorParams.robot()
    assert p.dc_gain() == pytest.approx(0.81, abs=0.005)
    motor = PMDCMotor(p, dt=0.01)
    for _ in range(1000):  # 10 s ≫ the mechanical time constant
        motor.step(24.0)
    assert motor.omega == pytest.approx(19.5, abs=0.1)


def test_bench_tustin_coefficients_match_models_md():
    num, den = MotorParams.bench().tustin_tf(0.01)
    assert num == pytest.approx([0.03829, 0.07657, 0.03829], abs=2e-5)
    assert den == pytest.approx([1.0, -0.88098, -0.10372], abs=2e-5)
    # discrete DC gain sum(num)/sum(den) equals the continuous one (Tustin preserves it), ≈ 10.0
    assert sum(num) / sum(den) == pytest.approx(10.0, abs=0.05)


def test_continuous_tf_uses_corrected_eq79_constant_term():
    p = MotorParams.bench()
    _, den = p.continuous_tf()
    assert den[2] == pytest.approx(p.R_a * p.B_m + p.K_b * p.K_t)
    assert den[2] != pytest.approx(p.R_a * p.B_m + p.K_b / p.K_t)


def test_zoh_step_matches_ode_solution_with_load():
    p = MotorParams.robot()
    a, b = p.state_matrices()
    u = np.array([12.0, 0.3])
    sol = solve_ivp(lambda t, x: a @ x + b @ u, (0.0, 0.5), [0.0, 0.0], rtol=1e-10, atol=1e-12,
                    t_eval=np.arange(1, 51) * 0.01)
    motor = PMDCMotor(p, dt=0.01)
    for k in range(50):
        w, i = motor.step(12.0, 0.3)
        assert w == pytest.approx(sol.y[0, k], rel=1e-6, abs=1e-8)
        assert i == pytest.approx(sol.y[1, k], rel=1e-6, abs=1e-8)
    assert (motor.omega, motor.current) == pytest.approx(p.steady_state(12.0, 0.3), rel=0.05)


def test_mean_current_is_the_integral_over_the_step():
    p = MotorParams.robot()
    a, b = p.state_matrices()
    u = np.array([20.0, 0.0])
    sol = solve_ivp(lambda t, x: np.concatenate([a @ x[:2] + b @ u, [x[1]]]), (0.0, 0.01), [0.0, 0.0, 0.0],
                    rtol=1e-11, atol=1e-13)
    motor = PMDCMotor(p, dt=0.01)
    motor.step(20.0)
    assert motor.mean_current == pytest.approx(sol.y[2, -1] / 0.01, rel=1e-6)


def test_bad_parameters_are_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="R_a"):
        MotorParams(R_a=-1.0, K_b=1, K_t=1, L_a=1, B_m=1, J_eq=1)
    with pytest.raises(ValueError, match="dt"):
        MotorParams.robot().tustin_tf(math.nan)
