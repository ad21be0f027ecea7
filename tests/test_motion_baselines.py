"""PI Cohen–Coon / PID Ziegler–Nichols baselines from a FOPDT fit (docs/models.md "Control")."""

from __future__ import annotations

import numpy as np
import pytest

from models.motor import MotorParams, PMDCMotor
from services.motion import baselines as bl


def test_fit_recovers_a_known_fopdt():
    truth = bl.Fopdt(K=2.0, tau=0.5, theta=0.12)
    t = np.arange(0, 4.0, 0.01)
    y = truth.response(t, 3.0) + np.random.default_rng(0).normal(0, 0.01, t.size)
    fit = bl.fit_fopdt(t, y, 3.0)
    assert (fit.K, fit.tau, fit.theta) == pytest.approx((2.0, 0.5, 0.12), rel=0.03)


def test_tuning_rules_match_the_formulas():
    m = bl.Fopdt(K=2.0, tau=10.0, theta=1.0)  # r = 0.1
    zn = bl.ziegler_nichols_pid(m)
    assert (zn.kp, zn.ti, zn.td) == pytest.approx((6.0, 2.0, 0.5))
    cc = bl.cohen_coon_pi(m)
    assert (cc.kp, cc.ti) == pytest.approx((5.0 * (0.9 + 0.1 / 12), 30.3 / 11.0))
    assert bl.with_zoh_delay(m, 0.01).theta == pytest.approx(1.005)


def reaction_curve(params, u0=10.0, n=400):
    motor = PMDCMotor(params, 0.01)
    t = np.arange(n + 1) * 0.01
    return t, np.array([0.0] + [motor.step(u0)[0] for _ in range(n)])


@pytest.mark.parametrize("rule", [bl.ziegler_nichols_pid, bl.cohen_coon_pi])
def test_tuned_loops_track_the_bench_step_within_the_voltage_limit(rule):
    t, y = reaction_curve(MotorParams.bench())
    fit = bl.fit_fopdt(t, y, 10.0)
    assert fit.K == pytest.approx(MotorParams.bench().dc_gain(), rel=0.01)
    pid = bl.Pid(rule(bl.with_zoh_delay(fit, 0.01)), 0.01, u_max=24.0)
    motor = PMDCMotor(MotorParams.bench(), 0.01)
    w, us, ws = 0.0, [], []
    for _ in range(300):
        u = pid.step(100.0, w)
        w, _ = motor.step(u)
        us.append(u)
        ws.append(w)
    assert max(map(abs, us)) <= 24.0
    assert abs(ws[-1] - 100.0) < 0.5
    assert max(ws) < 110.0


def test_back_calculation_prevents_windup():
    g = bl.PidGains(kp=1.0, ti=0.1, td=0.0, rule="test")
    pid = bl.Pid(g, 0.01, u_max=1.0)
    for _ in range(500):  # error of 10 held for 5 s against a 1 V limit
        pid.step(10.0, 0.0)
    assert pid.u == 1.0
    u = pid.step(0.0, 0.5)  # the error reverses: the output must leave the limit at once
    assert u < 1.0
