"""High-level control: input/output state feedback linearisation (thesis §2.7, eq. 60–69) and the
differential-drive kinematics it sits on (§2.6, eq. 52–59).

Point B ahead of the axle at distance b (eq. 60–61)::

    x_b = x + b·cosθ,   y_b = y + b·sinθ

Its velocity is linear in (v, ω) (eq. 62–65; eq. 63 as printed has a sign typo — the matrix of
eq. 65 gives ẏ_b = v·sinθ + ω·b·cosθ)::

    [ẋ_b, ẏ_b]ᵀ = [[cosθ, −b·sinθ], [sinθ, b·cosθ]]·[v, ω]ᵀ,  det = b ≠ 0              (eq. 65, 66)
    [v, ω]ᵀ = [[cosθ, sinθ], [−sinθ/b, cosθ/b]]·[ẋ_b, ẏ_b]ᵀ                             (eq. 67)
    ẋ_b = k_x·(x_des − x_b),   ẏ_b = k_y·(y_des − y_b)                                    (eq. 68, 69)

Eq. 68–69 are pure proportional; with a moving reference they leave a lag proportional to the
speed. ``feedforward=True`` (default) adds the reference velocity (ẋ_des, ẏ_des), the standard
trajectory-tracking form of the same law (exact asymptotic tracking of B); ``False`` is the thesis.

Wheel speeds from (v, ω) (eq. 58–59): v_R = (2v + ωL)/(2r), v_L = (2v − ωL)/(2r). The wheels can
do |ω_wheel| ≤ 20 rad/s (thesis Table 1, ``models.robot``): when a wheel reference would exceed
that, v and ω are scaled down together (the path curvature v/ω is kept), then v and ω are also
clipped to their own limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from models.body import integrate_pose, unicycle
from models.body import wheel_speeds as wheel_refs
from models.robot import MAX_SPEED_M_S, MAX_TURN_RAD_S, MAX_WHEEL_RAD_S, WHEEL_RADIUS_M, WHEEL_SEPARATION_M

__all__ = ["IosflParams", "Odometry", "control", "point_b", "saturate", "unicycle", "wheel_refs"]


@dataclass(frozen=True)
class IosflParams:
    b: float = 0.2  # m, point B ahead of the axle (eq. 60); must be ≠ 0 (eq. 66)
    k_x: float = 1.0  # 1/s (eq. 68)
    k_y: float = 1.0  # 1/s (eq. 69)
    wheel_radius: float = WHEEL_RADIUS_M
    wheel_separation: float = WHEEL_SEPARATION_M
    max_wheel_rad_s: float = MAX_WHEEL_RAD_S
    max_v: float = MAX_SPEED_M_S  # 1.8 m/s: both wheels at 20 rad/s
    max_omega: float = MAX_TURN_RAD_S  # wheels opposite
    feedforward: bool = True

    def __post_init__(self) -> None:
        if self.b == 0.0 or not math.isfinite(self.b):
            raise ValueError("IOSFL: b must be a finite non-zero distance (eq. 66: det = b)")
        for name in ("k_x", "k_y", "wheel_radius", "wheel_separation", "max_wheel_rad_s", "max_v", "max_omega"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"IOSFL: {name} must be a finite positive number, got {v!r}")


def point_b(x: float, y: float, theta: float, b: float) -> tuple[float, float]:
    """Point B at distance b ahead of the axle: x_b = x + b·cosθ, y_b = y + b·sinθ (eq. 60–61)."""
    return x + b * math.cos(theta), y + b * math.sin(theta)


def saturate(v: float, omega: float, p: IosflParams) -> tuple[float, float, bool]:
    """Limit (v, ω) to what the wheels can do, keeping the curvature; returns (v, ω, saturated)."""
    v_r, v_l = wheel_refs(v, omega, p.wheel_radius, p.wheel_separation)
    peak = max(abs(v_r), abs(v_l))
    scale = 1.0
    if peak > p.max_wheel_rad_s:
        scale = p.max_wheel_rad_s / peak
    if abs(v) * scale > p.max_v:
        scale = p.max_v / abs(v)
    if abs(omega) * scale > p.max_omega:
        scale = p.max_omega / abs(omega)
    return v * scale, omega * scale, scale < 1.0


def control(x: float, y: float, theta: float, x_des: float, y_des: float, p: IosflParams,
            vx_des: float = 0.0, vy_des: float = 0.0) -> tuple[float, float, bool]:
    """IOSFL (eq. 62–69): pose and desired point (and its velocity) → saturated (v, ω, saturated).

    B (eq. 60–61) is driven toward the desired point by eq. 68–69; eq. 67 (the inverse of eq. 65,
    invertible since det = b ≠ 0, eq. 66) turns B's velocity into (v, ω).
    """
    c, s = math.cos(theta), math.sin(theta)
    xb, yb = point_b(x, y, theta, p.b)  # eq. 60–61
    xbd = p.k_x * (x_des - xb)  # eq. 68
    ybd = p.k_y * (y_des - yb)  # eq. 69
    if p.feedforward:
        xbd += vx_des
        ybd += vy_des
    v = c * xbd + s * ybd  # eq. 67
    omega = (-s * xbd + c * ybd) / p.b
    return saturate(v, omega, p)


@dataclass
class Odometry:
    """Dead reckoning from the wheel speeds (eq. 52–54), exact for constant (v, ω) over a step."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    r: float = WHEEL_RADIUS_M
    L: float = WHEEL_SEPARATION_M
    distance: float = 0.0

    def step(self, v_r: float, v_l: float, dt: float) -> None:
        v, omega = unicycle(v_r, v_l, self.r, self.L)  # eq. 52–54 as (v, ω)
        self.x, self.y, self.theta = integrate_pose(self.x, self.y, self.theta, v, omega, dt)  # eq. 55–57
        self.distance += abs(v) * dt
