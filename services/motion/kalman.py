"""Kalman filter on one wheel's PMDC model (thesis §2.5, eq. 45–51).

State x = [ω_m, i_a], input u = v_a (the voltage actually applied), measurement z = ω_m from the
encoder. Prediction and update (eq. 47–51)::

    x⁻ = A_d·x⁺ + B_d·u          P⁻ = A_d·P·A_dᵀ + Q                          (eq. 47, 48)
    K = P⁻Cᵀ(C·P⁻Cᵀ + R)⁻¹       x⁺ = x⁻ + K(z − C·x⁻)    P⁺ = (I − KC)P⁻      (eq. 49–51)

Q = diag(0.03, 0.03), R = 0.1 (thesis §5.1, docs/models.md "Control"). The discrete model is eq. 14:
``discretisation="euler"`` is the thesis's forward-Euler A_d = I + A_cΔ; the default ``"zoh"`` is
the exact one (e^{A_cΔ}), because Euler is unstable for the bench motor (|1 − R_aΔ/L_a| = 1.48 with
R_a = 9 Ω) and biased for the robot motor.

With a load torque the model leaves out (the body's rolling resistance and scrub, a slope) the
filter above is biased; :class:`DisturbanceKF` carries the load torque as a third state, a random
walk (``disturbance_model``): x = [ω, i, T_L], the motion loop's default.

Two implementations of the two-state filter with the same numbers:
- :class:`FilterpyWheelKF` wraps ``filterpy.kalman.KalmanFilter`` (the reference);
- :class:`WheelKF` is the same filter in scalar float arithmetic for the 100 Hz loop (tested equal).

Option (the thesis's suggested improvement, §5.1/§6): online noise-covariance estimation by
innovation-based adaptive estimation (IAE; Mehra 1972, Mohamed & Schwarz 1999). Over a sliding window
of N innovations d_k = z_k − C·x⁻_k the innovation covariance is Ĉ = mean(d²); then
R̂ = Ĉ − C·P⁻Cᵀ (floored) and Q̂ = K·Ĉ·Kᵀ (its diagonal, floored), re-estimated every step once the
window is full.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

# Thesis §5.1: process and measurement noise covariances "obtained by trial and error".
Q_DEFAULT = (0.03, 0.03)
R_DEFAULT = 0.1


@dataclass(frozen=True)
class AdaptiveConfig:
    """Innovation-based adaptive estimation of Q and R."""

    window: int = 100  # innovations per estimate (1 s at 100 Hz)
    r_min: float = 1e-3  # floor of R̂ (rad/s)²: a quantised encoder is never noise-free
    q_min: float = 1e-3  # floor of Q̂: Q̂ = KĈKᵀ shrinks K which shrinks Q̂ — without a floor the filter
    # would end up trusting the model alone and miss the load torque the model leaves out (T_L = 0)


def model_matrices(params, dt: float, discretisation: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
    """(A_d, B_d) of eq. 14 for the v_a input only (T_L = 0, thesis §2.2)."""
    a, b = discrete_matrices(params, dt, discretisation)
    return a, b[:, :1].copy()


def discrete_matrices(params, dt: float, discretisation: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
    """(A_d, B_d) of eq. 14 for both inputs (v_a, T_L), by ZOH or forward Euler."""
    if discretisation == "zoh":
        return params.zoh_matrices(dt)
    if discretisation == "euler":
        return params.euler_matrices(dt)
    raise ValueError(f"discretisation must be 'zoh' or 'euler', got {discretisation!r}")


class WheelKF:
    """Scalar-arithmetic KF for x = [ω, i] with a scalar measurement of ω (eq. 47–51).

    Process noise Q = diag(q11, q22) (eq. 45) and measurement noise R = r11 (eq. 46): ``q`` and ``r``.
    """

    __slots__ = ("a11", "a12", "a21", "a22", "b1", "b2", "q1", "q2", "r",
                 "w", "i", "p11", "p12", "p22", "innovation", "s", "k1", "k2",
                 "_pp11", "_adaptive", "_window")

    def __init__(self, A: np.ndarray, B: np.ndarray, q: tuple[float, float] = Q_DEFAULT, r: float = R_DEFAULT,
                 p0: float = 1.0, adaptive: AdaptiveConfig | None = None) -> None:
        self.a11, self.a12, self.a21, self.a22 = (float(v) for v in np.asarray(A).ravel())
        self.b1, self.b2 = (float(v) for v in np.asarray(B).ravel()[:2])
        self.q1, self.q2 = float(q[0]), float(q[1])
        self.r = float(r)
        self._adaptive = adaptive
        self._window: deque[float] = deque(maxlen=adaptive.window if adaptive else 1)
        self.reset(p0=p0)

    def reset(self, omega: float = 0.0, current: float = 0.0, p0: float = 1.0) -> None:
        self.w, self.i = float(omega), float(current)
        self.p11, self.p12, self.p22 = p0, 0.0, p0
        self.innovation = 0.0
        self.s = self.k1 = self.k2 = self._pp11 = 0.0
        self._window.clear()

    def predict(self, u: float) -> None:
        """Prediction, eq. 47–48, with the applied voltage u."""
        a11, a12, a21, a22 = self.a11, self.a12, self.a21, self.a22
        w, i = self.w, self.i
        self.w = a11 * w + a12 * i + self.b1 * u
        self.i = a21 * w + a22 * i + self.b2 * u
        p11, p12, p22 = self.p11, self.p12, self.p22
        # P⁻ = A P Aᵀ + Q (P symmetric)
        t11 = a11 * p11 + a12 * p12
        t12 = a11 * p12 + a12 * p22
        t21 = a21 * p11 + a22 * p12
        t22 = a21 * p12 + a22 * p22
        self.p11 = t11 * a11 + t12 * a12 + self.q1
        self.p12 = t11 * a21 + t12 * a22
        self.p22 = t21 * a21 + t22 * a22 + self.q2

    def update(self, z: float) -> float:
        """Update, eq. 49–51, with the measured speed z; returns the filtered speed."""
        p11, p12, p22 = self.p11, self.p12, self.p22
        s = p11 + self.r
        k1 = p11 / s
        k2 = p12 / s
        d = z - self.w
        self.w += k1 * d
        self.i += k2 * d
        # P⁺ = (I − KC)P⁻
        self.p11 = (1.0 - k1) * p11
        self.p12 = (1.0 - k1) * p12
        self.p22 = p22 - k2 * p12
        self.innovation, self.s, self.k1, self.k2, self._pp11 = d, s, k1, k2, p11
        if self._adaptive is not None:
            self._adapt(d)
        return self.w

    def step(self, u_prev: float, z: float) -> float:
        """Predict with the voltage applied over the last period, then correct with z."""
        self.predict(u_prev)
        return self.update(z)

    def _adapt(self, d: float) -> None:
        cfg = self._adaptive
        win = self._window
        win.append(d * d)
        if len(win) < win.maxlen:
            return
        c = sum(win) / len(win)
        self.r = max(c - self._pp11, cfg.r_min)
        self.q1 = max(self.k1 * self.k1 * c, cfg.q_min)
        self.q2 = max(self.k2 * self.k2 * c, cfg.q_min)


def disturbance_model(params, dt: float, discretisation: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
    """M11: (A, B) of eq. 14 with the load torque as a third state (a random walk): x = [ω, i, T_L], u = v_a.

    A = [[A_d, B_d[:, T_L]], [0, 0, 1]], B = [B_d[:, v_a]; 0]: eq. 12's −T_L/J term carried by the state
    (docs/models.md "Control"), so a load the model of eq. 47 leaves out no longer biases the estimate.
    """
    a, b = discrete_matrices(params, dt, discretisation)
    a3 = np.zeros((3, 3))
    a3[:2, :2] = a
    a3[:2, 2] = b[:, 1]
    a3[2, 2] = 1.0
    return a3, np.array([[b[0, 0]], [b[1, 0]], [0.0]])


def step_mean_measurement(params, dt: float) -> tuple[np.ndarray, float]:
    """M12: (c, δ) with z_k = c·x_k + δ·u_{k−1}: the encoder's speed is the counts over the last step, the mean
    of ω over [k−1, k] (services/sim/sensors.py ``Encoder``, io_bridge's counts over Δ), not ω_k. Exact for
    the ZOH model: the mean is M·x_{k−1} + N·u_{k−1} (Van Loan, ``models.motor.zoh_with_mean``) and
    x_{k−1} = A⁻¹(x_k − B·u_{k−1})."""
    from models.motor import zoh_with_mean

    a, b = params.state_matrices()
    a3 = np.zeros((3, 3))
    a3[:2, :2] = a
    a3[:2, 2] = b[:, 1]
    b3 = np.array([[b[0, 0]], [b[1, 0]], [0.0]])
    ad, bd, m, n = zoh_with_mean(a3, b3, dt)
    ainv = np.linalg.inv(ad)
    c = (m @ ainv)[0]
    delta = float((n - m @ ainv @ bd)[0, 0])
    return c, delta


class DisturbanceKF:
    """Eq. 47–51 on x = [ω, i, T_L] (``disturbance_model``) in scalar arithmetic, the speed measured.

    Q = diag(q_ω, q_i, q_T) (eq. 45 with a third entry, the load torque's random walk per step), R = r
    (eq. 46). Same interface as :class:`WheelKF`; ``d`` is the estimated load torque [N·m].
    """

    __slots__ = ("a11", "a12", "g1", "a21", "a22", "g2", "b1", "b2", "q1", "q2", "q3", "r", "c1", "c2", "c3",
                 "delta", "_u", "w", "i", "d", "p11", "p12", "p13", "p22", "p23", "p33", "innovation")

    def __init__(self, A: np.ndarray, B: np.ndarray, q: tuple[float, float, float], r: float,
                 p0: float = 1.0, p0_load: float = 1.0,
                 measurement: tuple[np.ndarray, float] | None = None) -> None:
        """``measurement``: (c, δ) of z_k = c·x_k + δ·u_{k−1} (``step_mean_measurement``); None: z_k = ω_k."""
        c, delta = measurement if measurement is not None else (np.array([1.0, 0.0, 0.0]), 0.0)
        self.c1, self.c2, self.c3 = (float(v) for v in np.asarray(c, dtype=float).ravel())
        self.delta = float(delta)
        self._u = 0.0
        a = np.asarray(A, dtype=float)
        if a.shape != (3, 3) or a[2, 0] != 0.0 or a[2, 1] != 0.0 or a[2, 2] != 1.0:
            raise ValueError("DisturbanceKF: A must be disturbance_model's 3×3 matrix (last row [0, 0, 1])")
        self.a11, self.a12, self.g1 = (float(v) for v in a[0])
        self.a21, self.a22, self.g2 = (float(v) for v in a[1])
        bb = np.asarray(B, dtype=float).ravel()
        self.b1, self.b2 = float(bb[0]), float(bb[1])
        self.q1, self.q2, self.q3 = (float(v) for v in q)
        self.r = float(r)
        self.reset(p0=p0, p0_load=p0_load)

    def reset(self, omega: float = 0.0, current: float = 0.0, p0: float = 1.0, p0_load: float = 1.0) -> None:
        self.w, self.i, self.d = float(omega), float(current), 0.0
        self.p11, self.p12, self.p13, self.p22, self.p23, self.p33 = p0, 0.0, 0.0, p0, 0.0, p0_load
        self.innovation = 0.0

    def predict(self, u: float) -> None:
        """Eq. 47–48 with the applied voltage u (the load torque held: T_L⁻ = T_L⁺)."""
        a11, a12, g1, a21, a22, g2 = self.a11, self.a12, self.g1, self.a21, self.a22, self.g2
        w, i, d = self.w, self.i, self.d
        self._u = u
        self.w = a11 * w + a12 * i + g1 * d + self.b1 * u
        self.i = a21 * w + a22 * i + g2 * d + self.b2 * u
        p11, p12, p13, p22, p23, p33 = self.p11, self.p12, self.p13, self.p22, self.p23, self.p33
        # T = A·P, then P⁻ = T·Aᵀ + Q (P symmetric)
        t11 = a11 * p11 + a12 * p12 + g1 * p13
        t12 = a11 * p12 + a12 * p22 + g1 * p23
        t13 = a11 * p13 + a12 * p23 + g1 * p33
        t21 = a21 * p11 + a22 * p12 + g2 * p13
        t22 = a21 * p12 + a22 * p22 + g2 * p23
        t23 = a21 * p13 + a22 * p23 + g2 * p33
        self.p11 = t11 * a11 + t12 * a12 + t13 * g1 + self.q1
        self.p12 = t11 * a21 + t12 * a22 + t13 * g2
        self.p13 = t13
        self.p22 = t21 * a21 + t22 * a22 + t23 * g2 + self.q2
        self.p23 = t23
        self.p33 = p33 + self.q3

    def update(self, z: float) -> float:
        """Eq. 49–51 with the measured speed z (z = c·x + δ·u_{k−1}); returns the filtered speed."""
        c1, c2, c3 = self.c1, self.c2, self.c3
        p11, p12, p13, p22, p23, p33 = self.p11, self.p12, self.p13, self.p22, self.p23, self.p33
        h1 = p11 * c1 + p12 * c2 + p13 * c3  # P·cᵀ
        h2 = p12 * c1 + p22 * c2 + p23 * c3
        h3 = p13 * c1 + p23 * c2 + p33 * c3
        s = c1 * h1 + c2 * h2 + c3 * h3 + self.r
        k1, k2, k3 = h1 / s, h2 / s, h3 / s
        e = z - (c1 * self.w + c2 * self.i + c3 * self.d + self.delta * self._u)
        self.w += k1 * e
        self.i += k2 * e
        self.d += k3 * e
        self.p11 = p11 - k1 * h1  # P⁺ = P⁻ − K·(c·P⁻)
        self.p12 = p12 - k1 * h2
        self.p13 = p13 - k1 * h3
        self.p22 = p22 - k2 * h2
        self.p23 = p23 - k2 * h3
        self.p33 = p33 - k3 * h3
        self.innovation = e
        return self.w

    def step(self, u_prev: float, z: float) -> float:
        """Predict with the voltage applied over the last period, then correct with z."""
        self.predict(u_prev)
        return self.update(z)


class FilterpyWheelKF:
    """The same filter through ``filterpy.kalman.KalmanFilter`` (reference implementation)."""

    def __init__(self, A: np.ndarray, B: np.ndarray, q: tuple[float, float] = Q_DEFAULT, r: float = R_DEFAULT,
                 p0: float = 1.0, adaptive: AdaptiveConfig | None = None) -> None:
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F = np.asarray(A, dtype=float).copy()
        kf.B = np.asarray(B, dtype=float).reshape(2, 1).copy()
        kf.H = np.array([[1.0, 0.0]])
        kf.Q = np.diag([float(q[0]), float(q[1])])
        kf.R = np.array([[float(r)]])
        kf.P = np.eye(2) * p0
        kf.x = np.zeros((2, 1))
        self.kf = kf
        self._adaptive = adaptive
        self._window: deque[float] = deque(maxlen=adaptive.window if adaptive else 1)

    @property
    def w(self) -> float:
        return float(self.kf.x[0, 0])

    @property
    def i(self) -> float:
        return float(self.kf.x[1, 0])

    @property
    def r(self) -> float:
        return float(self.kf.R[0, 0])

    def step(self, u_prev: float, z: float) -> float:
        kf = self.kf
        kf.predict(u=np.array([[u_prev]]))
        kf.update(np.array([[z]]))
        if self._adaptive is not None:
            cfg = self._adaptive
            d = float(kf.y[0, 0])
            self._window.append(d * d)
            if len(self._window) == self._window.maxlen:
                c = sum(self._window) / len(self._window)
                k = kf.K[:, 0]
                kf.R = np.array([[max(c - float(kf.P_prior[0, 0]), cfg.r_min)]])
                kf.Q = np.diag([max(float(k[0]) ** 2 * c, cfg.q_min), max(float(k[1]) ** 2 * c, cfg.q_min)])
        return self.w


def steady_state_gain(A: np.ndarray, q: tuple[float, float] = Q_DEFAULT, r: float = R_DEFAULT) -> np.ndarray:
    """Steady-state Kalman gain (discrete Riccati equation), for analysis and tests."""
    from scipy.linalg import solve_discrete_are

    C = np.array([[1.0, 0.0]])
    P = solve_discrete_are(np.asarray(A).T, C.T, np.diag(q), np.array([[r]]))
    return (P @ C.T / (C @ P @ C.T + r)).ravel()
