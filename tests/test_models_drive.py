"""The body's inertia in the wheel dynamics (models.body mass matrix, models.motor.DriveTrain, the plant).

Truth: the closed-form response of eq. 11–12 with the reflected inertia, the rigid-body equations
written out independently (m·v̇ = ΣF, I_z·θ̈ = (b/2)·ΔF), and the energy balance of each port.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from models import robot
from models.body import (
    ROBOT_MASS_KG,
    ROBOT_YAW_INERTIA_KGM2,
    BodyParams,
    DiffDriveBody,
    kinetic_energy,
    wheel_mass_matrix,
)
from models.motor import DriveTrain, MotorParams, PMDCMotor, coupled_state_matrices, zoh_with_mean
from services.sim.plant import Plant, PlantConfig

R, B = robot.WHEEL_RADIUS_M, robot.WHEEL_SEPARATION_M
FREE = BodyParams(rolling_coeff=0.0, turn_torque_nm=0.0)  # no load torque: the closed forms apply


def step_response(p: MotorParams, j: float, v: float, t: np.ndarray) -> np.ndarray:
    """ω(t) of eq. 11–12 with inertia j after a voltage step from rest, in closed form:
    L·J·s² + (R·J + L·B)·s + (R·B + K_b·K_t) = 0 has real roots s1, s2 and
    ω(t) = ω∞·(1 + (s2·e^{s1·t} − s1·e^{s2·t})/(s1 − s2)), ω∞ = K_t·v/(R·B + K_b·K_t)."""
    a2, a1, a0 = p.L_a * j, p.R_a * j + p.L_a * p.B_m, p.R_a * p.B_m + p.K_b * p.K_t
    disc = cmath.sqrt(a1 * a1 - 4 * a2 * a0)  # complex roots (an underdamped mode) give the same real ω(t)
    s1, s2 = (-a1 + disc) / (2 * a2), (-a1 - disc) / (2 * a2)
    w_inf = p.K_t * v / a0
    return np.real(w_inf * (1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2)))


def test_the_reflected_inertia_is_the_rigid_body_figure():
    p = MotorParams.robot()
    m_s, m_c = wheel_mass_matrix(ROBOT_MASS_KG, ROBOT_YAW_INERTIA_KGM2)
    # driving: the whole mass on two wheels, m·r²/2 each: 22 kg → 0.0891 kg·m², beside the wheel-referred motor
    # and gearbox's N·J_eq = 13.79 × 0.0031 = 0.0427 kg·m² (docs/models.md "Robot motor")
    assert m_s + m_c == pytest.approx(ROBOT_MASS_KG * R * R / 2, rel=1e-12)
    assert p.J_eq == pytest.approx(0.0031 * 1.0146 / 0.07358, rel=1e-12)
    assert m_s + m_c + p.J_eq == pytest.approx(0.1318, abs=1e-4)
    # turning: I_z·θ̈ = (b/2)·(F_R − F_L) with F = ∓(J_θ − J)·ω̇/r and θ̇ = 2rω/b ⇒ J_θ − J = 2·I_z·r²/b²
    assert m_s - m_c == pytest.approx(2 * ROBOT_YAW_INERTIA_KGM2 * R * R / B ** 2, rel=1e-12)
    # plate of Table 1's 650 × 330 mm
    assert ROBOT_YAW_INERTIA_KGM2 == pytest.approx(22.0 * (0.65 ** 2 + 0.33 ** 2) / 12, rel=1e-12)


def test_straight_step_accelerates_the_body_with_the_reflected_inertia():
    """12 V on both wheels from rest: each wheel follows eq. 11–12 with J + m·r²/2 (not J alone), the
    body moves at r·ω and does not turn."""
    plant = Plant(PlantConfig(body=FREE))
    p = plant.drive.params
    j_v = p.J_eq + ROBOT_MASS_KG * R * R / 2
    n = 300
    w = np.array([plant.step(12.0, 12.0).omega_right for _ in range(n)])
    t = np.arange(1, n + 1) * plant.dt
    assert plant.v_applied == [12.0, 12.0]
    np.testing.assert_allclose(w, step_response(p, j_v, 12.0, t), rtol=1e-9, atol=1e-9)
    assert plant.drive.omega_left == pytest.approx(plant.drive.omega_right, abs=1e-12)
    assert plant.body.theta == pytest.approx(0.0, abs=1e-12)
    # the first-order view: τ = J_v·R_a/(R_a·B_m + K_b·K_t) ≈ 0.12 s (the armature's L/R = 31 ms apart)
    tau = j_v * p.R_a / (p.R_a * p.B_m + p.K_b * p.K_t)
    w_inf = p.K_t * 12.0 / (p.R_a * p.B_m + p.K_b * p.K_t)
    assert w[-1] == pytest.approx(w_inf * (1 - math.exp(-(3.0 - p.L_a / p.R_a) / tau)), rel=0.01)
    # and slower than the motor alone (τ ≈ 40 ms), which is near ω∞ after 0.1 s
    alone = PMDCMotor(p)
    w_alone = [alone.step(12.0)[0] for _ in range(10)][-1]
    assert w_alone > 0.85 * w_inf and w[9] < 0.6 * w_inf
    dist = plant.body.distance_m
    assert dist == pytest.approx(R * np.sum(0.5 * (w + np.concatenate(([0.0], w[:-1])))) * plant.dt, rel=1e-9)


def test_pure_turn_uses_the_yaw_inertia():
    """±12 V: the wheels follow eq. 11–12 with J + 2·I_z·r²/b², the robot turns on the spot."""
    plant = Plant(PlantConfig(body=FREE))
    p = plant.drive.params
    j_t = p.J_eq + 2 * ROBOT_YAW_INERTIA_KGM2 * R * R / B ** 2
    n = 200
    outs = [plant.step(-12.0, 12.0) for _ in range(n)]
    w = np.array([o.omega_right for o in outs])
    t = np.arange(1, n + 1) * plant.dt
    np.testing.assert_allclose(w, step_response(p, j_t, 12.0, t), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose([o.omega_left for o in outs], -w, rtol=1e-12, atol=1e-12)
    assert math.hypot(plant.body.x, plant.body.y) < 1e-9
    # heading: θ̇ = r·(ω_R − ω_L)/b integrated over the step averages
    w_avg = 0.5 * (w + np.concatenate(([0.0], w[:-1])))
    assert plant.body.theta == pytest.approx(np.sum(2 * R * w_avg / B) * plant.dt, rel=1e-9)


def test_inertia_off_is_the_motor_alone():
    p = MotorParams.robot()
    drive = DriveTrain(p, *BodyParams(inertia=False).wheel_mass_matrix())
    ml, mr = PMDCMotor(p), PMDCMotor(p)
    for k in range(200):
        vl, vr, tl, tr = 10 + math.sin(k / 7), 12 - math.cos(k / 9), 0.05 * math.sin(k / 5), 0.03
        drive.step(vl, vr, tl, tr)
        ml.step(vl, tl)
        mr.step(vr, tr)
        assert (drive.omega_left, drive.omega_right) == pytest.approx((ml.omega, mr.omega), rel=1e-9, abs=1e-12)
        assert (drive.mean_left, drive.mean_right) == pytest.approx((ml.mean_current, mr.mean_current),
                                                                    rel=1e-9, abs=1e-12)


def test_mode_decomposition_equals_the_coupled_four_state_zoh():
    """The fast path (two 2-state modes) is the exact ZOH of the coupled system with both armatures on."""
    p = MotorParams.robot()
    m_s, m_c = BodyParams().wheel_mass_matrix()
    drive = DriveTrain(p, m_s, m_c)
    ad, bd, m, n = zoh_with_mean(*coupled_state_matrices(p, m_s, m_c), drive.dt)
    x = np.zeros(4)
    for k in range(300):
        u = np.array([14 + 4 * math.sin(k / 11), 14 + 4 * math.cos(k / 13), 0.08, 0.06 + 0.02 * math.sin(k / 3)])
        mean = m @ x + n @ u
        x = ad @ x + bd @ u
        drive.step(*u)
        np.testing.assert_allclose([drive.omega_left, drive.omega_right, drive.current_left, drive.current_right], x,
                                   rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose([drive.mean_left, drive.mean_right], mean[2:], rtol=1e-9, atol=1e-9)


def test_an_open_armature_wheel_is_swung_by_the_body():
    """Right wheel driven, left armature open (driver fault): only the right wheel pushes. Rigid body:
    the free wheel J·ω̇_L = −r·F_L with F_L = m·v̇/2 − I_z·θ̈/b, v̇ = r(ω̇_R + ω̇_L)/2, θ̈ = r(ω̇_R − ω̇_L)/b, so
    ω̇_L/ω̇_R = −(m·r²/4 − I_z·r²/b²)/(J + m·r²/4 + I_z·r²/b²): it turns backwards (B_m·ω neglected over 50 ms)."""
    plant = Plant(PlantConfig(body=FREE), faults=[])
    plant.driver_fault[0] = True
    for _ in range(5):
        out = plant.step(12.0, 12.0)
    assert out.motor_left_a == 0.0 and plant.v_applied[0] == 0.0
    lin, rot = ROBOT_MASS_KG * R * R / 4, ROBOT_YAW_INERTIA_KGM2 * R * R / B ** 2
    assert out.omega_left / out.omega_right == pytest.approx(-(lin - rot) / (plant.drive.params.J_eq + lin + rot),
                                                             rel=0.06)
    assert out.omega_right > 0 > out.omega_left


def test_energy_ledger_over_a_whole_run_referred_to_the_wheel():
    """The robot's motor (Table 13 referred to the wheel, K_t' = K_b): over accelerating, turning,
    regenerative braking (0 < v_a < K_b·ω) and plugging, electrical energy in = copper + magnetic +
    viscous friction + load-torque work + the body's kinetic energy (½mv² + ½I_zθ̇² + ½JΣω²), to
    10⁻⁶ of the electrical energy (the trapezoidal sums at 0.1 ms)."""
    p = MotorParams.robot()
    e = _energy_run(p, BodyParams())
    assert e["electrical"] > 100.0 and e["load"] > 1.0 and e["regen"] > 1.0
    # measured 1.3e-8: the trapezoidal sums of R·i², B·ω² and T_L·ω̄ at 0.1 ms
    assert e["electrical"] == pytest.approx(e["copper"] + e["magnetic"] + e["friction"] + e["load"] + e["kinetic"],
                                            rel=1e-6)
    assert e["emf"] == pytest.approx(e["shaft"], rel=1e-12)  # the transducer: K_b·ω·i out is K_t'·i·ω in


def test_the_printed_table13_model_creates_energy():
    """Table 13 as printed (K_b = 13.8·K_t) taken with wheel-side inertia and loads: each port balances
    (v·i = R·i² + d(½Li²)/dt + K_b·ω·i; K_t·i·ω = B·ω² + T_L·ω + dE_k/dt) but the back-EMF power is 13.8×
    the shaft power: the model the robot's motor replaced (docs/models.md "Robot motor")."""
    p = MotorParams.table13()
    e = _energy_run(p, BodyParams())
    assert e["electrical"] == pytest.approx(e["copper"] + e["magnetic"] + e["emf"], rel=2e-4)
    assert e["shaft"] == pytest.approx(e["friction"] + e["load"] + e["kinetic"], rel=2e-3)
    assert e["emf"] == pytest.approx(p.gear_ratio * e["shaft"], rel=1e-12)


def test_referred_to_the_wheel_keeps_eq79_voltage_to_speed_and_current():
    """K_t' = K_b, J' = N·J_eq, B' = N·B_m: ω/v_a and i_a/v_a are the same transfer functions (eq. 79
    normalised by its constant term), DC gain 0.8132 rad/s/V (Table 1's 20 rad/s at 24 V)."""
    t13, rob = MotorParams.table13(), MotorParams.robot()
    assert t13.gear_ratio == pytest.approx(1.0146 / 0.07358) and rob.gear_ratio == 1.0
    (n1,), d1 = t13.continuous_tf()
    (n2,), d2 = rob.continuous_tf()
    np.testing.assert_allclose(np.array([n2, *d2]) / d2[2], np.array([n1, *d1]) / d1[2], rtol=1e-12)
    assert rob.dc_gain() == pytest.approx(0.8132, abs=1e-4) and t13.dc_gain() == pytest.approx(rob.dc_gain())
    # voltage → current: the armature current's response is the same too (ZOH steps from rest)
    m1, m2 = PMDCMotor(t13), PMDCMotor(rob)
    for k in range(300):
        v = 24.0 if k < 150 else 6.0
        assert m2.step(v) == pytest.approx(m1.step(v), rel=1e-9, abs=1e-12)
    # the load torque that does the same at the wheel is N times the printed model's
    m1.reset()
    m2.reset()
    for _ in range(200):
        w1, i1 = m1.step(12.0, 0.05)
        w2, i2 = m2.step(12.0, 0.05 * t13.gear_ratio)
    assert (w2, i2) == pytest.approx((w1, i1), rel=1e-9)


def _hard_stop(p: MotorParams, dt: float = 1e-4) -> tuple[float, float]:
    """(energy returned to the bridges, kinetic energy lost) of a regenerative hard stop of the robot from
    its 24 V speed: each wheel held at v_a = K_b·ω/2 (the most power a generator of resistance R_a gives
    back) until it is below 0.5 rad/s, with the body's load torques."""
    body = BodyParams()
    drive = DriveTrain(p, *body.wheel_mass_matrix(), dt=dt)
    w0 = p.dc_gain() * 24.0
    drive.reset(w0, w0)
    loads = DiffDriveBody(body)
    def ek() -> float:
        return kinetic_energy(p.J_eq, body.mass_kg, body.yaw_inertia_kgm2, drive.omega_left, drive.omega_right)
    e0, returned = ek(), 0.0
    while drive.omega_right > 0.5:
        v = 0.5 * p.K_b * drive.omega_right
        drive.step(v, v, *loads.load_torques(drive.omega_left, drive.omega_right))
        returned -= v * (drive.mean_left + drive.mean_right) * dt
    return returned, e0 - ek()


def test_a_hard_stop_returns_no_more_than_the_kinetic_energy_lost():
    """The issue's criterion: a stop from full speed gives the bus at most the kinetic energy lost (the rest
    heats R_a, B_m and the load); the printed Table 13 model gave back several times it."""
    returned, lost = _hard_stop(MotorParams.robot())
    assert lost > 5.0 and 0.05 < returned / lost <= 1.0
    returned13, lost13 = _hard_stop(MotorParams.table13())
    assert returned13 / lost13 > 1.5


def _energy_run(p: MotorParams, body: BodyParams, dt: float = 1e-4, seconds: float = 4.0) -> dict[str, float]:
    """Drive accelerate / turn / regenerative braking / plugging with the body's load torques; integrate each term."""
    m_s, m_c = body.wheel_mass_matrix()
    drive = DriveTrain(p, m_s, m_c, dt)
    loads = DiffDriveBody(body)
    e = dict.fromkeys(("electrical", "regen", "copper", "magnetic", "emf", "shaft", "friction", "load"), 0.0)
    n = int(round(seconds / dt))
    for k in range(n):
        t = k * dt
        if t < 1.0:
            vl, vr = 12.0, 12.0
        elif t < 2.0:
            vl, vr = 6.0, 16.0
        elif t < 3.0:  # regenerative braking: below the back-EMF
            vl, vr = 0.4 * p.K_b * drive.omega_left, 0.4 * p.K_b * drive.omega_right
        else:
            vl, vr = -4.0, -2.0
        w0 = (drive.omega_left, drive.omega_right)
        i0 = (drive.current_left, drive.current_right)
        tl, tr = loads.load_torques(*w0)
        drive.step(vl, vr, tl, tr)
        w1 = (drive.omega_left, drive.omega_right)
        i1 = (drive.current_left, drive.current_right)
        for j, (v, tq) in enumerate(((vl, tl), (vr, tr))):
            wm, im = 0.5 * (w0[j] + w1[j]), 0.5 * (i0[j] + i1[j])
            pe = v * (drive.mean_left, drive.mean_right)[j]  # what the bridge delivers (exact)
            e["electrical"] += pe * dt
            e["regen"] -= min(pe, 0.0) * dt
            e["copper"] += p.R_a * 0.5 * (i0[j] ** 2 + i1[j] ** 2) * dt
            e["magnetic"] += 0.5 * p.L_a * (i1[j] ** 2 - i0[j] ** 2)
            e["emf"] += p.K_b * wm * im * dt
            e["shaft"] += p.K_t * wm * im * dt
            e["friction"] += p.B_m * 0.5 * (w0[j] ** 2 + w1[j] ** 2) * dt
            e["load"] += tq * wm * dt
    e["kinetic"] = kinetic_energy(p.J_eq, body.mass_kg, body.yaw_inertia_kgm2, *w1, body.wheel_radius_m,
                                  body.wheel_separation_m)
    return e
