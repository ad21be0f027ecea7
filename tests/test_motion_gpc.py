"""GPC (thesis eq. 20–44) against a brute-force solution of its cost, and in closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from models.motor import MotorParams, PMDCMotor
from services.motion import gpc


def bench_model():
    return gpc.plant_from_tustin(*MotorParams.bench().tustin_tf(0.01))


def simulate_increments(a, b, y_past, du_past, du_future):
    """Run A(z)·y = b(z)·Δu (eq. 26) forward from the given histories (newest first)."""
    A = np.convolve(a, [1.0, -1.0])
    ys = list(y_past)  # y_k, y_{k-1}, …
    dus = list(du_past)  # Δu_{k-1}, Δu_{k-2}, …
    out = []
    for du in du_future:
        dus.insert(0, du)
        y_next = -sum(A[j + 1] * ys[j] for j in range(len(A) - 1)) + sum(b[j] * dus[j] for j in range(len(b)))
        ys.insert(0, y_next)
        out.append(y_next)
    return np.array(out)


def test_tustin_model_matches_models_md():
    a, b = bench_model()
    assert np.allclose(b, [0.03829, 0.07657, 0.03829], atol=5e-6)
    assert np.allclose(a, [1.0, -0.88098, -0.10372], atol=5e-6)
    assert sum(b) / sum(a) == pytest.approx(10.0, abs=0.02)  # DC gain (docs/models.md)


def test_prediction_matrices_equal_forward_simulation():
    a, b = bench_model()
    rng = np.random.default_rng(0)
    n_y = 12
    H, P, Q = gpc.prediction_matrices(a, b, n_y)
    y_past = rng.normal(size=Q.shape[1])
    du_past = rng.normal(size=P.shape[1])
    du_fut = rng.normal(size=n_y)
    truth = simulate_increments(a, b, y_past, du_past, du_fut)
    assert np.allclose(H @ du_fut + P @ du_past + Q @ y_past, truth, atol=1e-10)


@pytest.mark.parametrize("n_y,n_u,lam", [(10, 10, 1.0), (50, 50, 1000.0), (20, 3, 5.0)])
def test_first_move_equals_brute_force_least_squares(n_y, n_u, lam):
    """P_r·(r − free response) is the first element of argmin ‖r − y‖² + λ‖Δu‖² (eq. 36–42)."""
    a, b = bench_model()
    g = gpc.design(a, b, n_y, lam, n_u)
    rng = np.random.default_rng(1)
    y_past = rng.normal(50, 5, size=g.Q.shape[1])
    du_past = rng.normal(size=g.P.shape[1])
    r = 100.0
    free = simulate_increments(a, b, y_past, du_past, np.zeros(n_y))
    cols = [simulate_increments(a, b, np.zeros_like(y_past), np.zeros_like(du_past),
                                np.eye(n_y)[j]) for j in range(n_u)]
    G = np.column_stack(cols)  # dynamic matrix built by simulation, not from H
    M = np.vstack([G, np.sqrt(lam) * np.eye(n_u)])
    rhs = np.concatenate([r - free, np.zeros(n_u)])
    best = np.linalg.lstsq(M, rhs, rcond=None)[0]
    law = g.pr_sum * r - g.D @ du_past - g.N @ y_past  # eq. 44
    assert law == pytest.approx(best[0], rel=1e-9, abs=1e-9)
    ctrl = gpc.Gpc(g)
    ctrl._y = list(y_past[1:]) + [0.0]  # the controller will shift in y_k itself
    ctrl._du = list(du_past)
    ctrl.u = 3.0
    assert ctrl.step(r, y_past[0]) == pytest.approx(3.0 + best[0], rel=1e-9)


def closed_loop(g, steps, ref, u_max=np.inf, params=None):
    motor = PMDCMotor(params or MotorParams.bench(), 0.01)
    c = gpc.Gpc(g, u_max=u_max)
    ys, us = [], []
    y = 0.0
    for k in range(steps):
        u = c.step(ref(k), y)
        y, _ = motor.step(u)
        ys.append(y)
        us.append(u)
    return np.array(ys), np.array(us)


def test_step_on_exact_motor_tracks_without_offset():
    a, b = bench_model()
    g = gpc.design(a, b, 10, 1.0)  # the bench tuning (thesis §4.3.3)
    ys, us = closed_loop(g, 300, lambda k: 100.0)
    assert abs(ys[-1] - 100.0) < 0.1  # integral action of the CARIMA model (eq. 25)
    assert abs(us[-1] - 100.0 / MotorParams.bench().dc_gain()) < 0.05


def test_closed_loop_poles_predict_simulated_growth():
    a, b = bench_model()
    g = gpc.design(a, b, 1, 0.01)  # aggressive design …
    plant_a, plant_b = a, [5.0 * x for x in b]  # … on a plant with 5× the gain
    rho = max(abs(gpc.closed_loop_poles(plant_a, plant_b, g)))
    assert rho > 1.0
    c = gpc.Gpc(g)
    ys = list(np.zeros(3))
    us = [0.0] * 3
    out = []
    for _k in range(200):
        y = -plant_a[1] * ys[0] - plant_a[2] * ys[1] + sum(plant_b[j] * us[j] for j in range(3))
        ys.insert(0, y)
        us.insert(0, c.step(1.0, y))
        out.append(y)
    e = np.abs(np.array(out) - 1.0)
    growth = (e[150:].max() / e[100:150].max()) ** (1 / 50)  # envelope growth per step
    assert growth == pytest.approx(rho, rel=0.02)


def test_thesis_stability_cases_on_bench_motor():
    """Thesis Fig. 23–26. n_y 50/λ 1000 and both λ = 1 cases are stable; the thesis reports n_y 10/λ 1000
    as unstable (Fig. 24) — on the Tustin model it is stable but very slow (dominant pole ≈ 0.99)."""
    a, b = bench_model()
    rho = {(ny, lam): max(abs(gpc.closed_loop_poles(a, b, gpc.design(a, b, ny, lam))))
           for ny, lam in [(50, 1000.0), (10, 1000.0), (50, 1.0), (10, 1.0)]}
    assert all(r < 1.0 for r in rho.values())
    assert rho[(10, 1000.0)] > 0.985 > rho[(50, 1000.0)] > rho[(10, 1.0)]
    slow, _ = closed_loop(gpc.design(a, b, 10, 1000.0), 200, lambda k: 100.0)
    fast, _ = closed_loop(gpc.design(a, b, 10, 1.0), 200, lambda k: 100.0)
    assert slow[-1] < 98.0  # not within 2 % after 2 s …
    assert np.all(np.abs(fast[30:] - 100.0) < 2.0)  # … where λ = 1 settles in 0.3 s


def test_constraint_without_windup():
    a, b = bench_model()
    g = gpc.design(a, b, 10, 1.0)
    ys, us = closed_loop(g, 500, lambda k: 400.0 if k < 200 else 100.0, u_max=24.0)  # 400 rad/s needs 40 V
    assert us.max() <= 24.0 and us.min() >= -24.0
    assert us[199] == 24.0
    assert us[200] < 24.0  # leaves the limit at once: nothing wound up
    assert abs(ys[-1] - 100.0) < 0.5
    assert ys[300:].min() > 99.0 - 5.0  # no undershoot from a wound-up memory


def test_state_predictions_equal_forward_simulation():
    """y→ = H·Δu→ + Φ·x + Γ·u_{k−1} of ``state_prediction_matrices`` is the model run forward (independent loop)."""
    p = MotorParams.robot()
    from services.motion import kalman

    A, B = kalman.disturbance_model(p, 0.01)
    C = np.array([1.0, 0.0, 0.0])
    n_y, n_u = 12, 4
    H, phi, gamma = gpc.state_prediction_matrices(A, B, C, n_y, n_u)
    rng = np.random.default_rng(2)
    x0, u_prev, du = rng.normal(size=3), 3.0, rng.normal(size=n_u)
    x, u, ys = x0.copy(), u_prev, []
    for j in range(n_y):
        u = u + (du[j] if j < n_u else 0.0)
        x = A @ x + B.ravel() * u
        ys.append(C @ x)
    np.testing.assert_allclose(H @ du + phi @ x0 + gamma * u_prev, ys, rtol=1e-12, atol=1e-12)


def test_state_gpc_is_offset_free_under_load_and_follows_a_previewed_ramp():
    """Fed the true state (with the load torque), the law tracks a step against 1 N·m without offset, and with
    the reference known ahead (r→ of eq. 42) and n_u = n_y it follows a ramp with no lag."""
    from services.motion.controller import state_gpc_gains

    p = MotorParams.robot()

    class State:
        w = i = d = 0.0

    for preview in (False, True):
        motor, st = PMDCMotor(p), State()
        ctrl = gpc.StateGpc(state_gpc_gains(p, 0.01, 38, 0.0165, None), st)
        t = np.arange(500) * 0.01
        ref = np.clip((t - 0.5) * 2.0, 0.0, 6.0) if preview else np.full(500, 6.0)
        load = 1.0
        err = []
        for k in range(500):
            st.w, st.i, st.d = motor.omega, motor.current, load
            err.append(ref[k] - motor.omega)
            u = ctrl.step(ref[k], motor.omega, r_future=ref[k + 1:k + 39] if preview else None)
            motor.step(u, load)
        if preview:
            assert abs(np.mean(err[100:300])) < 1e-3  # on the ramp
        assert abs(err[-1]) < 1e-6


def test_the_tuning_rule_horizon_is_longer_than_the_settling_time():
    """Thesis §4.3.2: n_y beyond the plant's settling time. The settling time from the closed form of eq. 11–12's
    step response (two real or complex poles) for each mode of the robot."""
    import cmath

    from services.motion.config import MotionSection
    from services.motion.controller import design_params, gpc_tuning

    cfg = MotionSection()
    for mode in design_params(cfg):
        a2, a1, a0 = mode.L_a * mode.J_eq, mode.R_a * mode.J_eq + mode.L_a * mode.B_m, mode.R_a * mode.B_m + \
            mode.K_b * mode.K_t
        disc = cmath.sqrt(a1 * a1 - 4 * a2 * a0)
        s1, s2 = (-a1 + disc) / (2 * a2), (-a1 - disc) / (2 * a2)
        t = np.arange(1, 3001) * 0.01
        y = np.real(1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))  # ω/ω∞
        settle = t[np.nonzero(np.abs(y - 1.0) > 0.02)[0][-1]]
        n_y, lam, n_u = gpc_tuning(cfg, mode)
        assert settle < n_y * 0.01 <= settle + 0.02 and n_u is None
        assert lam == pytest.approx(0.025 * (mode.K_t / a0) ** 2)  # λ = 0.025·K², K the DC gain of eq. 79
