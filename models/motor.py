"""Permanent-magnet DC motor (thesis §2.2, eq. 11–14) with exact zero-order-hold discretisation.

Continuous model (eq. 11, 12), state x = [ω_m, i_a], inputs u = [v_a, T_L]::

    v_a      = R_a·i_a + L_a·di_a/dt + K_b·ω_m                     (eq. 11)
    dω_m/dt  = (K_t/J_eq)·i_a − (B_m/J_eq)·ω_m − T_L/J_eq          (eq. 12)

    dx/dt = A_c·x + B_c·u,  A_c = [[−B_m/J, K_t/J], [−K_b/L, −R_a/L]],
                            B_c = [[0, −1/J], [1/L, 0]]            (eq. 13)

The thesis discretises eq. 13 by Euler to get eq. 14; here the simulator uses the exact ZOH
discretisation A_d = e^{A_c·Δ}, B_d = A_c⁻¹(A_d − I)·B_c (inputs held over the step), which is stable
for any Δ, and exposes the Euler form too (``euler_matrices``) for controllers that follow the thesis.

Transfer function ω_m/v_a (eq. 78–79) with eq. 79's typo corrected (docs/models.md,
"Bench (dSPACE) motor")::

    G(s) = K_t / (L_a·J_eq·s² + (R_a·J_eq + L_a·B_m)·s + R_a·B_m + K_b·K_t)

``tustin_tf(Δ)`` is MATLAB's ``c2d(G, Δ, 'tustin')``. Eq. 80 itself cannot be reproduced from
Table 9 (docs/models.md); the modified Table 9 motor gives num ≈ [0.03829, 0.07657, 0.03829],
den ≈ [1, −0.88098, −0.10372].

Parameter sets (docs/models.md, "PMDC motors"):
- ``MotorParams.robot()``: thesis Table 13, identified on the robot and referred to the wheel
  (DC gain ≈ 0.81 rad/s/V, so 24 V ≈ 19.5 rad/s ≈ Table 1's 20 rad/s). K_b ≠ K_t (1.0146 vs
  0.07358) is what the thesis identified: kept as is. One consequence: with K_b ≠ K_t the motor
  is not energy-conservative as a transducer (mechanical power K_t·i·ω ≠ back-EMF power K_b·ω·i);
  the electrical side (what the bus sees) follows eq. 11 exactly, which is what matters for power.
- ``MotorParams.bench()``: thesis Table 9 with the modified R_a = 9 Ω used for the GPC bench tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.robot import CONTROL_PERIOD_S


@dataclass(frozen=True)
class MotorParams:
    """PMDC parameters (SI units: Ω, V·s/rad, N·m/A, H, N·m·s/rad, kg·m²)."""

    R_a: float
    K_b: float
    K_t: float
    L_a: float
    B_m: float
    J_eq: float

    def __post_init__(self) -> None:
        for name in ("R_a", "K_b", "K_t", "L_a", "B_m", "J_eq"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"MotorParams.{name} must be a finite positive number, got {value!r}")

    @classmethod
    def robot(cls) -> MotorParams:
        """Thesis Table 13 (docs/models.md "Robot motor"): the robot's motors, referred to the wheel."""
        return cls(R_a=1.13091922, K_b=1.0146, K_t=0.07358, L_a=0.0345, B_m=0.014, J_eq=0.0031)

    @classmethod
    def bench(cls) -> MotorParams:
        """Thesis Table 9 with the modified R_a = 9 Ω (docs/models.md "Bench (dSPACE) motor")."""
        return cls(R_a=9.0, K_b=0.06578, K_t=0.06578, L_a=0.0363, B_m=2.4945e-4, J_eq=5.2574e-4)

    # ----------------------------------------------------------------------------- continuous model
    def state_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(A_c, B_c) of eq. 13, eq. 11 (armature) and eq. 12 (shaft) in state form; x = [ω_m, i_a], u = [v_a, T_L]."""
        J, L = self.J_eq, self.L_a
        a = np.array([[-self.B_m / J, self.K_t / J], [-self.K_b / L, -self.R_a / L]])
        b = np.array([[0.0, -1.0 / J], [1.0 / L, 0.0]])
        return a, b

    def continuous_tf(self) -> tuple[list[float], list[float]]:
        """ω_m/v_a = C_c(sI − A_c)⁻¹B_c (eq. 78), i.e. eq. 79 (typo corrected), as (num, den) in powers of s."""
        num = [self.K_t]
        den = [
            self.L_a * self.J_eq,
            self.R_a * self.J_eq + self.L_a * self.B_m,
            self.R_a * self.B_m + self.K_b * self.K_t,
        ]
        return num, den

    def dc_gain(self) -> float:
        """Steady-state ω_m per volt: K_t / (R_a·B_m + K_b·K_t) (eq. 79 at s = 0)."""
        return self.K_t / (self.R_a * self.B_m + self.K_b * self.K_t)

    def steady_state(self, v_a: float, t_load: float = 0.0) -> tuple[float, float]:
        """(ω_m, i_a) at equilibrium of eq. 11–12 for constant v_a and load torque."""
        det = self.R_a * self.B_m + self.K_b * self.K_t
        omega = (self.K_t * v_a - self.R_a * t_load) / det
        current = (self.B_m * v_a + self.K_b * t_load) / det
        return omega, current

    # ------------------------------------------------------------------------------ discretisations
    def tustin_tf(self, dt: float) -> tuple[list[float], list[float]]:
        """Eq. 80: bilinear (Tustin) discretisation of eq. 79 at step dt: (num, den) in powers of z⁻¹, den[0] = 1.

        With s = c·(z−1)/(z+1), c = 2/dt, for G(s) = b0 / (a2·s² + a1·s + a0)::

            num = b0·[1, 2, 1],  den = [a2c² + a1c + a0, 2(a0 − a2c²), a2c² − a1c + a0]

        (MATLAB ``c2d(tf(num, den), dt, 'tustin')``), normalised so den[0] = 1.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"tustin_tf: dt must be a finite positive number, got {dt!r}")
        (b0,), (a2, a1, a0) = self.continuous_tf()
        c = 2.0 / dt
        d0 = a2 * c * c + a1 * c + a0
        d1 = 2.0 * (a0 - a2 * c * c)
        d2 = a2 * c * c - a1 * c + a0
        num = [b0 / d0, 2.0 * b0 / d0, b0 / d0]
        den = [1.0, d1 / d0, d2 / d0]
        return num, den

    def zoh_matrices(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH discretisation: A_d = e^{A_c·dt}, B_d = ∫₀^dt e^{A_c·τ}dτ·B_c (Van Loan block exponential)."""
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"zoh_matrices: dt must be a finite positive number, got {dt!r}")
        from scipy.linalg import expm

        a, b = self.state_matrices()
        block = np.zeros((4, 4))
        block[:2, :2] = a * dt
        block[:2, 2:] = b * dt
        e = expm(block)
        return e[:2, :2].copy(), e[:2, 2:].copy()

    def euler_matrices(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Forward-Euler discretisation used by the thesis for eq. 14: A_d = I + A_c·dt, B_d = B_c·dt."""
        a, b = self.state_matrices()
        return np.eye(2) + a * dt, b * dt


class PMDCMotor:
    """One motor stepped with the exact ZOH matrices in scalar math (fast: no numpy per step).

    ``step(v_a, t_load)`` advances by Δ with v_a and T_L held (ZOH) and returns (ω_m, i_a) at the
    end of the step. ``mean_current`` is the average armature current over the last step (exact
    under ZOH: the integral of the state over the step), used by the bus for charge/energy balance.
    """

    __slots__ = (
        "params", "dt", "omega", "current", "mean_current",
        "_a11", "_a12", "_a21", "_a22", "_b11", "_b12", "_b21", "_b22",
        "_m21", "_m22", "_n21", "_n22",
    )

    def __init__(self, params: MotorParams, dt: float = CONTROL_PERIOD_S, omega0: float = 0.0,
                 current0: float = 0.0) -> None:
        self.params = params
        self.dt = dt
        self.omega = float(omega0)
        self.current = float(current0)
        self.mean_current = float(current0)
        ad, bd = params.zoh_matrices(dt)
        self._a11, self._a12, self._a21, self._a22 = (float(v) for v in ad.ravel())
        self._b11, self._b12, self._b21, self._b22 = (float(v) for v in bd.ravel())
        # Mean of i_a over the step: (1/dt)·∫₀^dt x(τ)dτ = M·x0 + N·u with
        # M = (1/dt)·∫e^{Aτ}dτ and N = (1/dt)·∫∫ e^{Aσ}dσdτ·B (third block of the Van Loan exponential).
        from scipy.linalg import expm

        a, b = params.state_matrices()
        block = np.zeros((6, 6))
        block[:2, :2] = a * dt
        block[:2, 2:4] = np.eye(2) * dt
        block[2:4, 4:6] = np.eye(2) * dt
        e = expm(block)
        m = e[:2, 2:4] / dt
        n = (e[:2, 4:6] / dt) @ b
        self._m21, self._m22 = float(m[1, 0]), float(m[1, 1])
        self._n21, self._n22 = float(n[1, 0]), float(n[1, 1])

    def step(self, v_a: float, t_load: float = 0.0) -> tuple[float, float]:
        """Advance one Δ with v_a [V] and load torque T_L [N·m] held; returns (ω_m, i_a)."""
        w, i = self.omega, self.current
        self.mean_current = self._m21 * w + self._m22 * i + self._n21 * v_a + self._n22 * t_load
        self.omega = self._a11 * w + self._a12 * i + self._b11 * v_a + self._b12 * t_load
        self.current = self._a21 * w + self._a22 * i + self._b21 * v_a + self._b22 * t_load
        return self.omega, self.current

    def coast(self, t_load: float = 0.0) -> tuple[float, float]:
        """Advance one Δ with the armature open (H-bridge disabled): i_a = 0, eq. 12 alone, exact.

        ω(Δ) = ω₀·e^{−Δ·B/J} − (T_L/B_m)·(1 − e^{−Δ·B/J}).
        """
        p = self.params
        a = math.exp(-self.dt * p.B_m / p.J_eq)
        w0 = self.omega
        w1 = w0 * a - (t_load / p.B_m) * (1.0 - a)
        if w0 != 0.0 and (w1 > 0.0) != (w0 > 0.0):  # Coulomb-like load stops the wheel, never reverses it
            w1 = 0.0
        self.omega = w1
        self.current = 0.0
        self.mean_current = 0.0
        return self.omega, 0.0

    def reset(self, omega: float = 0.0, current: float = 0.0) -> None:
        self.omega = float(omega)
        self.current = float(current)
        self.mean_current = float(current)
