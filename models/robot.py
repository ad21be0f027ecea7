"""The robot's fixed dimensions and timing (thesis Table 1, §3.1, §4.3.1), stated once for every package.

Source: the thesis "Hybrid power system design for autonomous ground robots", Table 1 "Robot
Specifications" (dimensions, encoder, maximum speed, masses); the control period is the
Δ = 0.01 s with which the thesis discretises the motor (§4.3.1) and samples the pack voltage
(§4.1.5). Every other package imports these names instead of repeating the numbers (docs/models.md,
"Robot").
"""

from __future__ import annotations

import math

WHEEL_RADIUS_M = 0.09  # Table 1: wheel radius r
WHEEL_SEPARATION_M = 0.59  # Table 1: distance between the wheels L (track width)
MAX_WHEEL_RAD_S = 20.0  # Table 1: maximum speed (of a wheel)
MOTOR_RATED_V = 24.0  # Table 1: PMDC motor rated voltage
CHASSIS_MASS_KG = 10.0  # Table 1: chassis weight
MAX_PAYLOAD_KG = 18.0  # Table 1: maximum weight the robot can carry
CHASSIS_SIZE_M = (0.65, 0.33, 0.30)  # Table 1: length × width × height

ENCODER_PULSES_PER_REV = 1024  # Table 1: YUMO E6B2-CWZ3E, 1024 P/R
QUADRATURE_EDGES = 4  # ×4 decoding of the A/B channels (both edges of both channels)
ENCODER_COUNTS_PER_REV = ENCODER_PULSES_PER_REV * QUADRATURE_EDGES  # 4096 counts per wheel revolution

CONTROL_PERIOD_S = 0.01  # Δ: thesis §4.3.1 (motor discretisation) and §4.1.5 (voltage sampling), 100 Hz

RAD_PER_COUNT = 2.0 * math.pi / ENCODER_COUNTS_PER_REV  # wheel angle of one encoder count
MAX_SPEED_M_S = MAX_WHEEL_RAD_S * WHEEL_RADIUS_M  # 1.8 m/s: both wheels at 20 rad/s
MAX_TURN_RAD_S = 2.0 * MAX_WHEEL_RAD_S * WHEEL_RADIUS_M / WHEEL_SEPARATION_M  # wheels at ±20 rad/s (eq. 54)


def wheel_speed_from_counts(counts: float, dt_s: float = CONTROL_PERIOD_S) -> float:
    """Wheel speed [rad/s] from the encoder counts accumulated over ``dt_s``: counts · 2π / 4096 / Δ."""
    return counts * RAD_PER_COUNT / dt_s
