"""The pure motion loop (IOSFL + KF + wheel controllers), alone and on the simulator's plant (experiments.harness)."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.harness import run_mission, speed_loop
from experiments.motion import criteria
from models.body import BodyParams
from services.motion import gpc, mission
from services.motion.config import MotionSection
from services.motion.controller import MotionController, design_params, gpc_gains, gpc_tuning

L_PATH = mission.Mission("L", np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 4.0]]), 0.6)


@pytest.mark.parametrize("controller", ["gpc", "pi-cc", "pid-zn"])
def test_each_controller_follows_a_path(controller):
    cfg = MotionSection.model_validate({"controller": controller})
    r = run_mission(cfg, L_PATH, encoder_noise_rad_s=0.5)
    assert r.end_reason == "done"
    assert max(r.trace["cross_track"]) < 0.5  # the 90° corner is cut by less than half a metre
    assert r.totals.seconds == pytest.approx(12.0 / 0.6, rel=0.1)
    assert max(max(map(abs, r.trace["left_v"])), max(map(abs, r.trace["right_v"]))) <= 24.0 + 1e-9  # the bus limit


def test_command_limited_by_bus_voltage_and_zero_without_bus():
    ctrl = MotionController(MotionSection(), L_PATH)
    ctrl.on_position(-3.0, 0.0)  # far behind the reference: wants full speed
    r = ctrl.step(0.0, 0.0, 0.01, 6.0)
    assert 0.0 < max(abs(r.left_v), abs(r.right_v)) <= 6.0
    assert ctrl.step(0.0, 0.0, 0.01, 0.0).left_v == 0.0


def test_midg_heading_option_uses_yaw():
    cfg = MotionSection.model_validate({"iosfl": {"heading": "midg"}})
    ctrl = MotionController(cfg, L_PATH)
    ctrl.on_heading(1.0)
    assert ctrl.odo.theta == 1.0
    odo_only = MotionController(MotionSection(), L_PATH)
    odo_only.on_heading(1.0)
    assert odo_only.odo.theta == 0.0


@pytest.mark.parametrize("predictor", ["carima", "kf"])
def test_hold_keeps_reference_and_resumes_without_bump(predictor):
    # carima: the design before the KF predictor (n_y 50, n_u 3, λ 10), whose Δu memory the hold must keep true
    gcfg = {"predictor": "carima", "n_y": 50, "n_u": 3, "lam": 10.0} if predictor == "carima" else {}
    ctrl = MotionController(MotionSection.model_validate({"gpc": gcfg}), L_PATH)
    ctrl.on_position(0.0, 0.0)
    for _ in range(50):
        ctrl.step(3.0, 3.0, 0.01, 24.0)
    s_ref = ctrl.tracker.s_ref
    for _ in range(100):
        r = ctrl.hold(3.0, 3.0, 0.01)
        assert r.left_v == 0.0 and r.right_v == 0.0
    assert ctrl.tracker.s_ref == s_ref  # the reference waited
    if predictor == "carima":
        r = ctrl.step(3.0, 3.0, 0.01, 24.0)
        assert abs(r.left_v) < 5.0  # first command after the hold starts from the applied zero (the Δu memory)
        return
    # the state-predicted law needs only u_{k−1}: after the hold it is the recorded zero, so the command is the
    # one a fresh controller on the same filter state gives (nothing of the pre-hold commands survives)
    assert ctrl.drive.u == 0.0 and ctrl.turn.u == 0.0
    fresh = gpc.StateGpc(ctrl.drive.gains, ctrl.kf_drive, ctrl.cfg.driver_limit_v)
    r = ctrl.step(3.0, 3.0, 0.01, 24.0)
    kf = ctrl.kf_drive
    expected = fresh.gains.pr_sum * 0.5 * (r.left_ref + r.right_ref) - float(
        fresh.gains.kx @ np.array([kf.w, kf.i, kf.d]))
    assert 0.5 * (r.left_v + r.right_v) == pytest.approx(min(expected, 24.0), rel=1e-9)


def test_loops_are_designed_on_the_eigen_inertias_of_the_plants_mass_matrix():
    cfg = MotionSection()
    driving, turning = design_params(cfg)
    j = MotionController(cfg, L_PATH).params.J_eq
    m_s, m_c = BodyParams().wheel_mass_matrix()
    eig = np.linalg.eigvalsh(np.array([[j + m_s, m_c], [m_c, j + m_s]]))  # independent of models.motor
    assert sorted([driving.J_eq, turning.J_eq]) == pytest.approx(list(eig), rel=1e-12)
    assert driving.J_eq == pytest.approx(j + BodyParams().mass_kg * 0.09 ** 2 / 2, rel=1e-12)  # J + m·r²/2, r Table 1
    off = design_params(MotionSection.model_validate({"body_inertia": False}))
    assert off[0].J_eq == off[1].J_eq == j
    bench = design_params(MotionSection.model_validate({"motor": "bench"}))
    assert bench[0] == bench[1]  # the bench motor carries no body


def test_gpc_step_on_the_robot_plant_settles_fast_without_overshoot():
    # 0 → 10 rad/s on the driving mode (the robot's two wheels together), ±24 V, encoder quantisation
    cfg = MotionSection()
    plant = design_params(cfg)[0]
    g = gpc_gains(plant, cfg.dt_s, *gpc_tuning(cfg, plant))
    c = criteria(speed_loop(plant, gpc.Gpc(g, 24.0), np.full(600, 10.0)))
    assert c["settling_s"] < 1.5
    assert c["overshoot_pct"] < 10.0
