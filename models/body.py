"""Differential-drive robot body (thesis §2.6, eq. 52–57) and its wheel load torque.

Kinematics (odometry model, eq. 52–54) with the wheel speeds as inputs::

    ẋ = (r/2)(ω_R + ω_L)·cos θ,   ẏ = (r/2)(ω_R + ω_L)·sin θ,   θ̇ = (r/L)(ω_R − ω_L)

i.e. the unicycle model (eq. 55–57) with v = r(ω_R + ω_L)/2 and ω = r(ω_R − ω_L)/L. Over one step
the wheel speeds are taken as their step average, and the pose is integrated exactly along the
resulting arc (no Euler heading error in turns). x is East, y North, θ counter-clockwise from East,
so the pose is directly in the ENU frame of the simulated GPS.

Load torque on each wheel (referred to the wheel, like Table 13's motor parameters):

    T_L = (m·g·C_rr·r/2)·tanh(ω/ω_s) + T_turn·tanh(ω/ω_s)·|ω_R − ω_L|/(|ω_R| + |ω_L| + ε)

rolling resistance of half the robot's weight per wheel (smoothed through zero with ω_s so the ZOH
motor step does not chatter at standstill), plus a scrub torque while turning (skid of the castor
and tyres). The body's inertia is the identified J_eq of Table 13 (identified on the robot).
The coefficients are calibrated so that battery-only driving of the default mission draws the
current behind Table 10's battery-only lifetime (docs/models.md "Robot body and load").
"""

from __future__ import annotations

import math

from pydantic import Field

from common.config import StrictModel
from models.robot import CHASSIS_MASS_KG, WHEEL_RADIUS_M, WHEEL_SEPARATION_M

G = 9.80665  # standard gravity [m/s²]
PACK_MASS_KG = 1.0  # thesis Table 4: one Li-ion pack
FUEL_CELL_MASS_KG = 0.5  # thesis Table 5: Aerostak 200 W stack
# laptop, hydrogen cylinder, supercapacitor, MIDG II, relays and wiring: not weighed in the thesis (docs/models.md)
ACCESSORIES_MASS_KG = 9.5
ROBOT_MASS_KG = CHASSIS_MASS_KG + 2 * PACK_MASS_KG + FUEL_CELL_MASS_KG + ACCESSORIES_MASS_KG  # 22 kg


def unicycle(v_r: float, v_l: float, r: float = WHEEL_RADIUS_M, L: float = WHEEL_SEPARATION_M) -> tuple[float, float]:
    """(v, ω) from the wheel speeds: the odometry model (eq. 52–54) equated to the unicycle (eq. 55–57).

    v = r·(v_R + v_L)/2,  ω = r·(v_R − v_L)/L.
    """
    return r * (v_r + v_l) / 2.0, r * (v_r - v_l) / L


def wheel_speeds(v: float, omega: float, r: float = WHEEL_RADIUS_M,
                 L: float = WHEEL_SEPARATION_M) -> tuple[float, float]:
    """(v_R, v_L) wheel angular speeds for the unicycle inputs (v, ω), eq. 58–59.

    v_R = (2v + ωL)/(2r),  v_L = (2v − ωL)/(2r).
    """
    return (2.0 * v + omega * L) / (2.0 * r), (2.0 * v - omega * L) / (2.0 * r)


def integrate_pose(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
    """Pose after ``dt`` of constant (v, ω): the exact integral of the unicycle model, eq. 55–57.

    ẋ = v·cos θ, ẏ = v·sin θ, θ̇ = ω: an arc of radius v/ω (a straight line when ω·Δ ≈ 0).
    """
    dth = omega * dt
    if abs(dth) < 1e-9:  # straight: θ constant over the step (midpoint heading)
        mid = theta + 0.5 * dth
        return x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), theta + dth
    rad = v / omega
    return (x + rad * (math.sin(theta + dth) - math.sin(theta)),
            y - rad * (math.cos(theta + dth) - math.cos(theta)), theta + dth)


class BodyParams(StrictModel):
    wheel_radius_m: float = Field(default=WHEEL_RADIUS_M, gt=0.0, description="Table 1")
    wheel_separation_m: float = Field(default=WHEEL_SEPARATION_M, gt=0.0, description="Table 1")
    mass_kg: float = Field(default=ROBOT_MASS_KG, gt=0.0,
                           description="chassis (Table 1) + 2 packs (Table 4) + fuel cell (Table 5) + accessories")
    rolling_coeff: float = Field(default=0.0072, ge=0.0, description="calibrated to Table 10's current, see module doc")
    turn_torque_nm: float = Field(default=0.05, ge=0.0, description="scrub torque while turning, calibrated")
    smooth_rad_s: float = Field(default=0.2, gt=0.0, description="tanh smoothing of Coulomb terms at standstill")


class DiffDriveBody:
    __slots__ = ("p", "x", "y", "theta", "distance_m", "_roll", "_turn", "_ws", "_r", "_sep")

    def __init__(self, params: BodyParams, x: float = 0.0, y: float = 0.0, theta: float = 0.0) -> None:
        self.p = params
        self.x, self.y, self.theta = float(x), float(y), float(theta)
        self.distance_m = 0.0
        self._roll = params.mass_kg * G * params.rolling_coeff * params.wheel_radius_m / 2.0
        self._turn = params.turn_torque_nm
        self._ws = params.smooth_rad_s
        self._r = params.wheel_radius_m
        self._sep = params.wheel_separation_m

    def load_torques(self, w_left: float, w_right: float) -> tuple[float, float]:
        """(T_L left, T_L right) in N·m at the given wheel speeds."""
        ws = self._ws
        tl = math.tanh(w_left / ws)
        tr = math.tanh(w_right / ws)
        scrub = self._turn * abs(w_right - w_left) / (abs(w_left) + abs(w_right) + ws)
        return (self._roll + scrub) * tl, (self._roll + scrub) * tr

    def step(self, w_left: float, w_right: float, dt: float) -> None:
        """Advance the pose with step-average wheel speeds (eq. 52–57, exact arc)."""
        v, w = unicycle(w_right, w_left, self._r, self._sep)
        self.x, self.y, self.theta = integrate_pose(self.x, self.y, self.theta, v, w, dt)
        self.distance_m += abs(v) * dt

    @property
    def yaw(self) -> float:
        """Heading wrapped to (−π, π]."""
        return math.atan2(math.sin(self.theta), math.cos(self.theta))
