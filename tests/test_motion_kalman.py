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


def _filterpy_disturbance_kf(A, B, q, r, c, delta, p0=1.0):
    """The three-state filter through filterpy: the measurement z − δ·u_{k−1} with H = c (reference)."""
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=1)
    kf.F, kf.B = np.asarray(A, float).copy(), np.asarray(B, float).reshape(3, 1).copy()
    kf.H, kf.Q, kf.R = np.asarray(c, float).reshape(1, 3), np.diag(q), np.array([[r]])
    kf.P, kf.x = np.eye(3) * p0, np.zeros((3, 1))
    return kf


def test_disturbance_filter_equals_filterpy():
    """The scalar three-state path (eq. 47–51 with x = [ω, i, T_L] and the step-mean measurement) is filterpy's."""
    p = MotorParams.robot()
    A, B = kalman.disturbance_model(p, 0.01)
    c, delta = kalman.step_mean_measurement(p, 0.01)
    q, r = (1e-3, 0.02, 0.5), 0.3
    fast = kalman.DisturbanceKF(A, B, q, r, p0=1.0, p0_load=1.0, measurement=(c, delta))
    ref = _filterpy_disturbance_kf(A, B, q, r, c, delta)
    rng = np.random.default_rng(5)
    for k in range(500):
        u = 12.0 * np.sin(k / 30.0)
        z = 8.0 * np.sin(k / 30.0) + rng.normal(0, 0.5)
        fast.step(u, z)
        ref.predict(u=np.array([[u]]))
        ref.update(np.array([[z - delta * u]]))
        np.testing.assert_allclose([fast.w, fast.i, fast.d], ref.x.ravel(), rtol=1e-9, atol=1e-9)


def test_step_mean_measurement_is_the_mean_speed_over_the_step():
    """z_k = c·x_k + δ·u_{k−1} is ∫ω dt/Δ over the last step (what the encoder's counts over Δ give), checked
    against a fine Euler integration of eq. 11–12 with a held voltage and load torque."""
    p = MotorParams.robot()
    c, delta = kalman.step_mean_measurement(p, 0.01)
    a, b = p.state_matrices()
    x, u, tl = np.array([3.0, 1.0]), 9.0, 0.4
    n = 20000
    h = 0.01 / n
    acc = 0.0
    for _ in range(n):
        acc += x[0] * h
        x = x + h * (a @ x + b @ np.array([u, tl]))
    assert c @ np.array([x[0], x[1], tl]) + delta * u == pytest.approx(acc / 0.01, rel=1e-4)


def test_the_load_torque_state_removes_the_bias_under_load():
    """A 1 N·m load at the wheel (the body's rolling resistance, models/body.py): the two-state filter of eq. 47
    (T_L = 0) estimates the speed high; with the load as a state the estimate and the load converge to the
    truth (the exact ZOH motor)."""
    p = MotorParams.robot()
    motor = PMDCMotor(p)
    A2, B2 = kalman.model_matrices(p, 0.01)
    A3, B3 = kalman.disturbance_model(p, 0.01)
    two = kalman.WheelKF(A2, B2, (1e-3, 0.02), 1.0)
    three = kalman.DisturbanceKF(A3, B3, (1e-3, 0.02, 1.0), 1.0)  # z = ω_k, as the motor's end-of-step speed
    u = 0.0
    for _ in range(600):
        w, _i = motor.step(u, 1.0)
        two.step(u, w)
        three.step(u, w)
        u = 15.0
    assert two.w - motor.omega > 0.1  # biased high: the model's missing load
    assert three.w == pytest.approx(motor.omega, abs=1e-3) and three.d == pytest.approx(1.0, abs=1e-3)
