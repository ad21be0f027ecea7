"""Wheel Kalman filter (thesis eq. 45–51): scalar path equals filterpy, and it filters."""

from __future__ import annotations

import numpy as np
import pytest

from models.motor import MotorParams, PMDCMotor
from services.motion import kalman


@pytest.mark.parametrize("adaptive", [None, kalman.AdaptiveConfig(window=50)])
@pytest.mark.parametrize("disc", ["zoh", "euler"])
def test_scalar_filter_equals_filterpy(adaptive, disc):
    A, B = kalman.model_matrices(MotorParams.robot(), 0.01, disc)
    fast = kalman.WheelKF(A, B, adaptive=adaptive)
    ref = kalman.FilterpyWheelKF(A, B, adaptive=adaptive)
    rng = np.random.default_rng(3)
    for k in range(600):
        u = 12.0 * np.sin(k / 40.0)
        z = 8.0 * np.sin(k / 40.0) + rng.normal(0, 0.5)
        assert fast.step(u, z) == pytest.approx(ref.step(u, z), abs=1e-9)
        assert fast.i == pytest.approx(ref.i, abs=1e-9)
    assert fast.r == pytest.approx(ref.r, rel=1e-9)


def test_gain_converges_to_riccati_solution():
    A, B = kalman.model_matrices(MotorParams.robot(), 0.01)
    f = kalman.WheelKF(A, B)
    for _ in range(2000):
        f.step(0.0, 0.0)
    assert [f.k1, f.k2] == pytest.approx(list(kalman.steady_state_gain(A)), abs=1e-8)


def noisy_run(filt, sigma, steps=3000, seed=7):
    motor = PMDCMotor(MotorParams.robot(), 0.01)
    rng = np.random.default_rng(seed)
    u = 0.0
    err_meas, err_est = [], []
    for k in range(steps):
        w, _ = motor.step(u)
        z = w + rng.normal(0, sigma)
        est = filt.step(u, z)
        err_meas.append(z - w)
        err_est.append(est - w)
        u = 12.0 + 6.0 * np.sign(np.sin(k / 150.0))
    return np.sqrt(np.mean(np.square(err_meas[500:]))), np.sqrt(np.mean(np.square(err_est[500:])))


def test_filter_reduces_encoder_noise_on_the_motor():
    A, B = kalman.model_matrices(MotorParams.robot(), 0.01)
    rms_meas, rms_est = noisy_run(kalman.WheelKF(A, B), sigma=1.0)
    assert rms_est < 0.6 * rms_meas


def test_adaptive_estimate_finds_measurement_noise():
    """Innovation-based estimation: R̂ tends to the true encoder noise variance."""
    A, B = kalman.model_matrices(MotorParams.robot(), 0.01)
    f = kalman.WheelKF(A, B, r=0.1, adaptive=kalman.AdaptiveConfig(window=500))
    noisy_run(f, sigma=1.5, steps=4000)
    assert f.r == pytest.approx(1.5 ** 2, rel=0.3)


def test_bad_discretisation_is_rejected():
    with pytest.raises(ValueError, match="discretisation"):
        kalman.model_matrices(MotorParams.robot(), 0.01, "tustin")


def test_euler_model_of_eq14_is_unstable_for_the_bench_motor_zoh_is_not():
    """Why the default discretisation is ZOH: eq. 14 (forward Euler) diverges for R_a = 9 Ω at Δ = 0.01 s."""
    euler, _ = kalman.model_matrices(MotorParams.bench(), 0.01, "euler")
    zoh, _ = kalman.model_matrices(MotorParams.bench(), 0.01, "zoh")
    assert max(abs(np.linalg.eigvals(euler))) > 1.0
    assert max(abs(np.linalg.eigvals(zoh))) < 1.0
