"""models.robot against thesis Table 1, and every package's defaults taken from it (no stale copy)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from models import robot
from models.body import BodyParams, DiffDriveBody, unicycle, wheel_speeds

TABLE1 = Path(__file__).resolve().parent / "data" / "reference" / "thesis-table01-robot.csv"


@pytest.fixture(scope="module")
def table1() -> dict[str, float]:
    with TABLE1.open() as f:
        return {row["quantity"]: float(row["value"]) for row in csv.DictReader(f)}


def test_constants_are_table1(table1):
    assert robot.WHEEL_RADIUS_M == table1["wheel_radius"]
    assert robot.WHEEL_SEPARATION_M == table1["wheel_separation"]
    assert robot.MAX_WHEEL_RAD_S == table1["max_wheel_speed"]
    assert robot.ENCODER_PULSES_PER_REV == table1["encoder_pulses_per_rev"]
    assert robot.MOTOR_RATED_V == table1["motor_rated_voltage"]
    assert robot.CHASSIS_MASS_KG == table1["chassis_mass"]
    assert robot.MAX_PAYLOAD_KG == table1["max_payload"]
    assert robot.CHASSIS_SIZE_M == (table1["chassis_length"], table1["chassis_width"], table1["chassis_height"])
    assert robot.ENCODER_COUNTS_PER_REV == 4 * 1024  # both edges of both quadrature channels


def test_derived_limits_follow_the_kinematics():
    # both wheels at 20 rad/s: v = r·ω; wheels at ±20 rad/s: the turn rate of eq. 54
    assert unicycle(20.0, 20.0) == pytest.approx((robot.MAX_SPEED_M_S, 0.0))
    assert unicycle(20.0, -20.0) == pytest.approx((0.0, robot.MAX_TURN_RAD_S))
    assert wheel_speeds(robot.MAX_SPEED_M_S, 0.0) == pytest.approx((20.0, 20.0))
    # one revolution of counts over one second is 2π rad/s
    assert robot.wheel_speed_from_counts(robot.ENCODER_COUNTS_PER_REV, 1.0) == pytest.approx(2 * math.pi)
    assert robot.wheel_speed_from_counts(1) == pytest.approx(2 * math.pi / 4096 / 0.01)


def test_robot_mass_is_within_what_the_chassis_carries():
    body = BodyParams()
    assert body.mass_kg - robot.CHASSIS_MASS_KG <= robot.MAX_PAYLOAD_KG
    assert body.wheel_radius_m == robot.WHEEL_RADIUS_M and body.wheel_separation_m == robot.WHEEL_SEPARATION_M


def test_service_defaults_come_from_models_robot():
    from services.io_bridge.calibration import Encoders
    from services.motion.config import IosflSection, MotionSection
    from services.motion.iosfl import IosflParams, Odometry
    from services.sim.plant import PlantConfig

    assert Encoders().counts_per_rev == robot.ENCODER_COUNTS_PER_REV
    ios = IosflSection()
    assert (ios.wheel_radius_m, ios.wheel_separation_m, ios.max_wheel_rad_s) == (
        robot.WHEEL_RADIUS_M, robot.WHEEL_SEPARATION_M, robot.MAX_WHEEL_RAD_S)
    assert MotionSection().dt_s == robot.CONTROL_PERIOD_S == PlantConfig().dt_s
    p = IosflParams()
    assert (p.wheel_radius, p.wheel_separation, p.max_v, p.max_omega) == (
        robot.WHEEL_RADIUS_M, robot.WHEEL_SEPARATION_M, robot.MAX_SPEED_M_S, robot.MAX_TURN_RAD_S)
    assert (Odometry().r, Odometry().L) == (robot.WHEEL_RADIUS_M, robot.WHEEL_SEPARATION_M)


def test_simulated_body_and_odometry_agree_on_a_circle():
    """The exact arc: at constant wheel speeds the body ends on the circle of radius (L/2)(ω_R + ω_L)/(ω_R − ω_L)."""
    from services.motion.iosfl import Odometry

    body, odo = DiffDriveBody(BodyParams()), Odometry()
    wl, wr = 4.0, 6.0
    for _ in range(1000):
        body.step(wl, wr, 0.01)
        odo.step(wr, wl, 0.01)
    radius = robot.WHEEL_SEPARATION_M / 2 * (wr + wl) / (wr - wl)
    assert math.hypot(body.x, body.y - radius) == pytest.approx(radius, rel=1e-12)
    assert (odo.x, odo.y, odo.theta) == pytest.approx((body.x, body.y, body.theta), abs=1e-12)
    assert body.distance_m == pytest.approx(robot.WHEEL_RADIUS_M * (wl + wr) / 2 * 10.0)
