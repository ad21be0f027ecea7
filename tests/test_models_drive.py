"""The body's inertia in the wheel dynamics (models.body mass matrix, models.motor.DriveTrain, the plant).

Truth: the closed-form response of eq. 11–12 with the reflected inertia, the rigid-body equations
written out independently (m·v̇ = ΣF, I_z·θ̈ = (b/2)·ΔF), and the energy balance of each port.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from models import robot
from models.body import ROBOT_MASS_KG, ROBOT_YAW_INERTIA_KGM2, BodyParams, kinetic_energy, wheel_mass_matrix
from models.motor import DriveTrain, MotorParams, PMDCMotor, coupled_state_matrices, zoh_with_mean
from services.sim.plant import Plant, PlantConfig

R, B = robot.WHEEL_RADIUS_M, robot.WHEEL_SEPARATION_M
FREE = BodyParams(rolling_coeff=0.0, turn_torque_nm=0.0)  # no load torque: the closed forms apply


def step_response(p: MotorParams, j: float, v: float, t: np.ndarray) -> np.ndarray:
    """ω(t) of eq. 11–12 with inertia j after a voltage step from rest, in closed form:
    L·J·s² + (R·J + L·B)·s + (R·B + K_b·K_t) = 0 has real roots s1, s2 and
    ω(t) = ω∞·(1 + (s2·e^{s1·t} − s1·e^{s2·t})/(s1 − s2)), ω∞ = K_t·v/(R·B + K_b·K_t)."""
    a2, a1, a0 = p.L_a * j, p.R_a * j + p.L_a * p.B_m, p.R_a * p.B_m + p.K_b * p.K_t
    disc = math.sqrt(a1 * a1 - 4 * a2 * a0)
    s1, s2 = (-a1 + disc) / (2 * a2), (-a1 - disc) / (2 * a2)
    w_inf = p.K_t * v / a0
    return w_inf * (1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))


def test_the_reflected_inertia_is_the_rigid_body_figure():
    p = MotorParams.robot()
    m_s, m_c = wheel_mass_matrix(ROBOT_MASS_KG, ROBOT_YAW_INERTIA_KGM2)
    # driving: the whole mass on two wheels, m·r²/2 each: 22 kg → 0.0891 kg·m² (≈ 0.09, 29 × the motor's J)
    assert m_s + m_c == pytest.approx(ROBOT_MASS_KG * R * R / 2, rel=1e-12)
    assert m_s + m_c + p.J_eq == pytest.approx(0.0922, abs=1e-4)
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
    # the first-order view: τ = J_v·R_a/(R_a·B_m + K_b·K_t) ≈ 1.15 s (the armature's L/R = 31 ms apart)
    tau = j_v * p.R_a / (p.R_a * p.B_m + p.K_b * p.K_t)
    w_inf = p.K_t * 12.0 / (p.R_a * p.B_m + p.K_b * p.K_t)
    assert w[-1] == pytest.approx(w_inf * (1 - math.exp(-(3.0 - p.L_a / p.R_a) / tau)), rel=0.01)
    # and far slower than the motor alone (τ ≈ 40 ms), which is near ω∞ after 0.1 s
    alone = PMDCMotor(p)
    w_alone = [alone.step(12.0)[0] for _ in range(10)][-1]
    assert w_alone > 0.85 * w_inf and w[9] < 0.1 * w_inf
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
    a_R = F·(1/m + b²/(4·I_z)), a_L = F·(1/m − b²/(4·I_z)), so the free wheel turns backwards at
    a_L/a_R of the driven one (the free wheel's own J neglected here: a 5 % effect)."""
    plant = Plant(PlantConfig(body=FREE), faults=[])
    plant.driver_fault[0] = True
    for _ in range(5):
        out = plant.step(12.0, 12.0)
    assert out.motor_left_a == 0.0 and plant.v_applied[0] == 0.0
    inv_m, rot = 1 / ROBOT_MASS_KG, B * B / (4 * ROBOT_YAW_INERTIA_KGM2)
    assert out.omega_left / out.omega_right == pytest.approx((inv_m - rot) / (inv_m + rot), rel=0.06)
    assert out.omega_right > 0 > out.omega_left


def _energy_run(p: MotorParams, body: BodyParams, dt: float = 1e-4, seconds: float = 3.0) -> dict[str, float]:
    """Drive accelerate / turn / brake (regeneration) with the body's load torques; integrate each term."""
    from models.body import DiffDriveBody

    m_s, m_c = body.wheel_mass_matrix()
    drive = DriveTrain(p, m_s, m_c, dt)
    loads = DiffDriveBody(body)
    e = dict.fromkeys(("electrical", "copper", "magnetic", "emf", "shaft", "friction", "load"), 0.0)
    n = int(round(seconds / dt))
    for k in range(n):
        t = k * dt
        vl, vr = (12.0, 12.0) if t < 1.0 else ((6.0, 16.0) if t < 2.0 else (-4.0, -2.0))
        w0 = (drive.omega_left, drive.omega_right)
        i0 = (drive.current_left, drive.current_right)
        tl, tr = loads.load_torques(*w0)
        drive.step(vl, vr, tl, tr)
        w1 = (drive.omega_left, drive.omega_right)
        i1 = (drive.current_left, drive.current_right)
        for j, (v, tq) in enumerate(((vl, tl), (vr, tr))):
            wm, im = 0.5 * (w0[j] + w1[j]), 0.5 * (i0[j] + i1[j])
            e["electrical"] += v * (drive.mean_left, drive.mean_right)[j] * dt  # what the bridge delivers (exact)
            e["copper"] += p.R_a * 0.5 * (i0[j] ** 2 + i1[j] ** 2) * dt
            e["magnetic"] += 0.5 * p.L_a * (i1[j] ** 2 - i0[j] ** 2)
            e["emf"] += p.K_b * wm * im * dt
            e["shaft"] += p.K_t * wm * im * dt
            e["friction"] += p.B_m * 0.5 * (w0[j] ** 2 + w1[j] ** 2) * dt
            e["load"] += tq * wm * dt
    e["kinetic"] = kinetic_energy(p.J_eq, body.mass_kg, body.yaw_inertia_kgm2, *w1, body.wheel_radius_m,
                                  body.wheel_separation_m)
    return e


def test_energy_balance_electrical_in_is_copper_friction_and_kinetic():
    """A conservative transducer (K_b = K_t): electrical energy in = copper + magnetic + viscous friction
    + load torque work + the body's kinetic energy (½mv² + ½I_zθ̇² + ½JΣω²)."""
    p = replace(MotorParams.robot(), K_b=MotorParams.robot().K_t * 10, K_t=MotorParams.robot().K_t * 10)
    e = _energy_run(p, BodyParams())
    assert e["kinetic"] > 1.0 and e["load"] > 1.0
    assert e["electrical"] == pytest.approx(e["copper"] + e["magnetic"] + e["friction"] + e["load"] + e["kinetic"],
                                            rel=2e-4)


def test_energy_balance_per_port_with_the_table13_motor():
    """Table 13's K_b ≠ K_t: the electrical port balances v·i = R·i² + d(½Li²)/dt + K_b·ω·i, the
    mechanical port K_t·i·ω = B·ω² + T_L·ω + dE_k/dt, with E_k the body's kinetic energy."""
    e = _energy_run(MotorParams.robot(), BodyParams())
    assert e["electrical"] == pytest.approx(e["copper"] + e["magnetic"] + e["emf"], rel=2e-4)
    assert e["shaft"] == pytest.approx(e["friction"] + e["load"] + e["kinetic"], rel=2e-3)
