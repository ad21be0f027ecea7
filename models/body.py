"""Differential-drive robot body (thesis §2.6, eq. 52–57) and its wheel load torque.

Kinematics (odometry model, eq. 52–54) with the wheel speeds as inputs::

    ẋ = (r/2)(ω_R + ω_L)·cos θ,   ẏ = (r/2)(ω_R + ω_L)·sin θ,   θ̇ = (r/L)(ω_R − ω_L)

i.e. the unicycle model (eq. 55–57) with v = r(ω_R + ω_L)/2 and ω = r(ω_R − ω_L)/L. Over one step
the wheel speeds are taken as their step average, and the pose is integrated exactly along the
resulting arc (no Euler heading error in turns). x is East, y North, θ counter-clockwise from East,
so the pose is directly in the ENU frame of the simulated GPS.

Load torque on each wheel, at the wheel (the torque balance of ``models.motor.MotorParams.robot()``,
Table 13 referred to the wheel with K_t' = K_b):

    T_L = (m·g·C_rr·r/2)·tanh(ω/ω_s) + T_turn·tanh(ω/ω_s)·|ω_R − ω_L|/(|ω_R| + |ω_L| + ε)

rolling resistance of half the robot's weight per wheel (smoothed through zero with ω_s so the ZOH
motor step does not chatter at standstill), plus a scrub torque while turning (skid of the castor
and tyres). The coefficients are calibrated so that battery-only driving of the default mission
draws the current behind Table 10's battery-only lifetime (docs/models.md "Robot body and load").

Body inertia reflected to the wheels (docs/equations.md "Coupled wheel dynamics"). With traction
forces F_L, F_R at the wheels, the body obeys m·v̇ = F_R + F_L and I_z·θ̈ = (b/2)(F_R − F_L) (b the
track L, I_z the yaw inertia about the vertical axis through the centre between the wheels), and
each wheel J·ω̇ = K_t·i − B_m·ω − T_L − r·F. With v = r(ω_R + ω_L)/2 and θ̇ = r(ω_R − ω_L)/b::

    r·F_R = M_s·ω̇_R + M_c·ω̇_L,   r·F_L = M_c·ω̇_R + M_s·ω̇_L
    M_s = m·r²/4 + I_z·r²/b²,    M_c = m·r²/4 − I_z·r²/b²

so the wheels' mass matrix is [[J + M_s, M_c], [M_c, J + M_s]]. Its eigenvectors are the common
mode (ω_R + ω_L)/2, which drives v, with J + M_s + M_c = J + m·r²/2, and the differential mode
(ω_R − ω_L)/2, which drives θ̇, with J + M_s − M_c = J + 2·I_z·r²/b² (``mode_inertias``).
I_z: the robot's mass spread uniformly over Table 1's 650 × 330 mm footprint (``box_yaw_inertia``).
"""

from __future__ import annotations

import math

from pydantic import Field

from common.config import StrictModel
from models.robot import CHASSIS_MASS_KG, CHASSIS_SIZE_M, WHEEL_RADIUS_M, WHEEL_SEPARATION_M

G = 9.80665  # standard gravity [m/s²]
PACK_MASS_KG = 1.0  # thesis Table 4: one Li-ion pack
FUEL_CELL_MASS_KG = 0.5  # thesis Table 5: Aerostak 200 W stack
# laptop, hydrogen cylinder, supercapacitor, MIDG II, relays and wiring: not weighed in the thesis (docs/models.md)
ACCESSORIES_MASS_KG = 9.5
ROBOT_MASS_KG = CHASSIS_MASS_KG + 2 * PACK_MASS_KG + FUEL_CELL_MASS_KG + ACCESSORIES_MASS_KG  # 22 kg


def box_yaw_inertia(mass_kg: float, length_m: float, width_m: float) -> float:
    """Yaw inertia of a uniform rectangular plate about its vertical centre axis: I_z = m·(l² + w²)/12."""
    return mass_kg * (length_m * length_m + width_m * width_m) / 12.0


# Table 1 footprint (650 × 330 mm) with the 22 kg: 0.974 kg·m² (docs/models.md "Robot body and load")
ROBOT_YAW_INERTIA_KGM2 = box_yaw_inertia(ROBOT_MASS_KG, CHASSIS_SIZE_M[0], CHASSIS_SIZE_M[1])


def wheel_mass_matrix(mass_kg: float, yaw_inertia_kgm2: float, r: float = WHEEL_RADIUS_M,
                      b: float = WHEEL_SEPARATION_M) -> tuple[float, float]:
    """(M_s, M_c): the body's inertia reflected to the wheels (module doc), in kg·m².

    M_s = m·r²/4 + I_z·r²/b² (a wheel's own acceleration), M_c = m·r²/4 − I_z·r²/b² (the other's).
    """
    lin = mass_kg * r * r / 4.0
    rot = yaw_inertia_kgm2 * r * r / (b * b)
    return lin + rot, lin - rot


def modal_inertias(j_wheel: float, m_s: float, m_c: float) -> tuple[float, float]:
    """(J_v, J_θ) = (J + M_s + M_c, J + M_s − M_c): the eigenvalues of the wheels' mass matrix
    [[J + M_s, M_c], [M_c, J + M_s]] (module doc). The plant (``models.motor.DriveTrain``) and the
    motion controller's design both get their inertias here (through ``models.motor.mode_params``)."""
    return j_wheel + m_s + m_c, j_wheel + m_s - m_c


def mode_inertias(j_wheel: float, mass_kg: float, yaw_inertia_kgm2: float, r: float = WHEEL_RADIUS_M,
                  b: float = WHEEL_SEPARATION_M) -> tuple[float, float]:
    """(J_v, J_θ): inertia of the common mode (driving, J + m·r²/2) and of the differential mode
    (turning, J + 2·I_z·r²/b²) of the wheels' mass matrix, ``j_wheel`` the motor's own J_eq."""
    return modal_inertias(j_wheel, *wheel_mass_matrix(mass_kg, yaw_inertia_kgm2, r, b))


def kinetic_energy(j_wheel: float, mass_kg: float, yaw_inertia_kgm2: float, w_left: float, w_right: float,
                   r: float = WHEEL_RADIUS_M, b: float = WHEEL_SEPARATION_M) -> float:
    """½·m·v² + ½·I_z·θ̇² + ½·J·(ω_L² + ω_R²) [J], v and θ̇ from the wheel speeds (eq. 52–54)."""
    v = r * (w_right + w_left) / 2.0
    yaw_rate = r * (w_right - w_left) / b
    return 0.5 * (mass_kg * v * v + yaw_inertia_kgm2 * yaw_rate * yaw_rate
                  + j_wheel * (w_left * w_left + w_right * w_right))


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
    yaw_inertia_kgm2: float = Field(default=ROBOT_YAW_INERTIA_KGM2, ge=0.0,
                                    description="uniform 22 kg over Table 1's 650 × 330 mm footprint")
    inertia: bool = Field(default=True, description="reflect the body's mass and yaw inertia to the wheels "
                                                    "(False: the motor's J_eq only, the model before)")
    # Torques at the wheel, for the wheel-referred motor (models.motor.MotorParams.robot, K_t' = K_b). The load
    # calibrated on Table 13's printed model (C_rr 0.0072, scrub 0.05 N·m) entered it divided by the gearbox
    # N = K_b/K_t = 13.79; at the wheel the same current draw is N times it: C_rr 0.0993, 0.689 N·m — rolling
    # resistance plus every drag the identified B_m leaves out (castor, tyre, gearbox under load), docs/models.md.
    rolling_coeff: float = Field(default=0.0993, ge=0.0, description="calibrated to Table 10's current with both "
                                 "drivers, at the wheel (docs/models.md \"Robot body and load\", docs/sim.md)")
    turn_torque_nm: float = Field(default=0.689, ge=0.0, description="scrub torque while turning at the wheel, "
                                  "calibrated")
    smooth_rad_s: float = Field(default=0.2, gt=0.0, description="tanh smoothing of Coulomb terms at standstill")

    def wheel_mass_matrix(self) -> tuple[float, float]:
        """(M_s, M_c) reflected to the wheels (zero with ``inertia`` off)."""
        if not self.inertia:
            return 0.0, 0.0
        return wheel_mass_matrix(self.mass_kg, self.yaw_inertia_kgm2, self.wheel_radius_m, self.wheel_separation_m)

    def mode_inertias(self, j_wheel: float) -> tuple[float, float]:
        """(J_v, J_θ) of the driving and turning modes for a motor of inertia ``j_wheel`` (module doc)."""
        if not self.inertia:
            return j_wheel, j_wheel
        return mode_inertias(j_wheel, self.mass_kg, self.yaw_inertia_kgm2, self.wheel_radius_m,
                             self.wheel_separation_m)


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
