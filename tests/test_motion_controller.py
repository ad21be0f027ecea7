"""The pure motion loop (IOSFL + KF + wheel controllers), alone and on the simulator's plant (experiments.harness)."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.harness import run_mission
from services.motion import mission
from services.motion.config import MotionSection
from services.motion.controller import MotionController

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


def test_hold_keeps_reference_and_resumes_without_bump():
    ctrl = MotionController(MotionSection(), L_PATH)
    ctrl.on_position(0.0, 0.0)
    for _ in range(50):
        ctrl.step(3.0, 3.0, 0.01, 24.0)
    s_ref = ctrl.tracker.s_ref
    for _ in range(100):
        r = ctrl.hold(3.0, 3.0, 0.01)
        assert r.left_v == 0.0 and r.right_v == 0.0
    assert ctrl.tracker.s_ref == s_ref  # the reference waited
    r = ctrl.step(3.0, 3.0, 0.01, 24.0)
    assert abs(r.left_v) < 5.0  # first command after the hold starts from the applied zero
