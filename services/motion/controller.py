"""The whole motion loop without I/O (thesis Fig. 44): position/heading → IOSFL → wheel references
→ per wheel a Kalman filter on the measured speed and a GPC (or PI/PID baseline) → motor voltages.

One :meth:`MotionController.step` per wheel sample (100 Hz):

1. each wheel's KF predicts with the voltage applied over the last period and corrects with the
   measured speed (eq. 47–51) — or passes the measurement through when the KF is off;
2. odometry (eq. 52–54) integrates the estimated wheel speeds; each ``gps/enu`` fix pulls the
   position towards it (:meth:`on_position`); the heading comes from odometry (default) or MIDG yaw;
3. the mission's moving reference point and IOSFL (eq. 60–69) give (v, ω), saturated to the wheels'
   20 rad/s, and the wheel references (eq. 58–59);
4. each wheel controller computes its voltage, limited to ±min(V_bus, driver limit) without wind-up.

Stale inputs and a finished mission command zero volts; the controllers' memories record that zero
was applied, so control resumes without a bump.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.motor import MotorParams, PMDCMotor
from services.motion import baselines, gpc, iosfl, kalman
from services.motion.config import MotionSection
from services.motion.mission import Mission, PathTracker


def motor_params(name: str) -> MotorParams:
    return MotorParams.robot() if name == "robot" else MotorParams.bench()


def gpc_gains(params: MotorParams, dt: float, n_y: int, lam: float, n_u: int | None = None) -> gpc.GpcGains:
    """GPC designed on the Tustin transfer function of the motor (thesis §4.3.1, docs/models.md)."""
    a, b = gpc.plant_from_tustin(*params.tustin_tf(dt))
    return gpc.design(a, b, n_y, lam, n_u)


def reaction_curve_fit(params: MotorParams, dt: float, u0: float = 12.0, horizon_s: float = 4.0) -> baselines.Fopdt:
    """FOPDT fit of the simulated open-loop step response (process reaction curve, thesis Fig. 22)."""
    motor = PMDCMotor(params, dt)
    n = int(round(horizon_s / dt))
    t = np.arange(n + 1) * dt
    y = np.array([0.0] + [motor.step(u0)[0] for _ in range(n)])
    return baselines.fit_fopdt(t, y, u0)


def baseline_gains(params: MotorParams, dt: float, which: str) -> baselines.PidGains:
    fit = baselines.with_zoh_delay(reaction_curve_fit(params, dt), dt)
    return baselines.cohen_coon_pi(fit) if which == "pi-cc" else baselines.ziegler_nichols_pid(fit)


def wheel_controller(cfg: MotionSection, params: MotorParams) -> gpc.Gpc | baselines.Pid:
    if cfg.controller == "gpc":
        return gpc.Gpc(gpc_gains(params, cfg.dt_s, cfg.gpc.n_y, cfg.gpc.lam, cfg.gpc.n_u), cfg.driver_limit_v)
    return baselines.Pid(baseline_gains(params, cfg.dt_s, cfg.controller), cfg.dt_s, cfg.driver_limit_v)


def wheel_filter(cfg: MotionSection, params: MotorParams) -> kalman.WheelKF | None:
    if not cfg.kalman.enabled:
        return None
    A, B = kalman.model_matrices(params, cfg.dt_s, cfg.kalman.discretisation)
    ad = kalman.AdaptiveConfig(window=cfg.kalman.adaptive_window) if cfg.kalman.adaptive else None
    return kalman.WheelKF(A, B, tuple(cfg.kalman.q), cfg.kalman.r, adaptive=ad)


@dataclass
class StepResult:
    left_v: float
    right_v: float
    left_ref: float
    right_ref: float
    left_est: float
    right_est: float
    v: float
    omega: float


class MotionController:
    """IOSFL + 2 KF + 2 wheel controllers for one robot (pure; the service wires it to the bus)."""

    def __init__(self, cfg: MotionSection, mission: Mission) -> None:
        self.cfg = cfg
        self.params = motor_params(cfg.motor)
        c = cfg.iosfl
        self.iosfl = iosfl.IosflParams(b=c.b, k_x=c.k_x, k_y=c.k_y, wheel_radius=c.wheel_radius_m,
                                       wheel_separation=c.wheel_separation_m, max_wheel_rad_s=c.max_wheel_rad_s,
                                       max_v=c.max_wheel_rad_s * c.wheel_radius_m,
                                       max_omega=2 * c.max_wheel_rad_s * c.wheel_radius_m / c.wheel_separation_m,
                                       feedforward=c.feedforward)
        self.odo = iosfl.Odometry(r=c.wheel_radius_m, L=c.wheel_separation_m)
        self.left = wheel_controller(cfg, self.params)
        self.right = wheel_controller(cfg, self.params)
        self.kf_left = wheel_filter(cfg, self.params)
        self.kf_right = wheel_filter(cfg, self.params)
        self.set_mission(mission)
        self.have_position = False
        self.last = StepResult(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.ref_xy = (0.0, 0.0)

    def set_mission(self, mission: Mission) -> None:
        self.mission = mission
        self.tracker = PathTracker(mission, self.cfg.max_lead_m)

    @property
    def done(self) -> bool:
        return self.tracker.done

    def on_position(self, e: float, n: float) -> None:
        """A gps/enu fix (thesis §4.4): the first one places the robot; later ones pull the odometry
        position towards the fix by ``gps_gain`` (complementary filter: GPS for the low frequencies,
        odometry eq. 52–53 for the high ones; gain 1 = every fix taken as is)."""
        if not self.have_position:
            self.odo.x, self.odo.y = e, n
            self.have_position = True
            return
        g = self.cfg.gps_gain
        self.odo.x += g * (e - self.odo.x)
        self.odo.y += g * (n - self.odo.y)

    def on_heading(self, yaw: float) -> None:
        """MIDG II yaw (ENU, CCW from East); used when [motion.iosfl] heading = "midg"."""
        if self.cfg.iosfl.heading == "midg":
            self.odo.theta = yaw

    def _filter(self, w_l: float, w_r: float) -> tuple[float, float]:
        if self.kf_left is None or self.kf_right is None:
            return w_l, w_r
        return self.kf_left.step(self.left.u, w_l), self.kf_right.step(self.right.u, w_r)

    def step(self, w_l: float, w_r: float, dt: float, bus_v: float) -> StepResult:
        """One control period with the measured wheel speeds (rad/s); returns the voltages to apply.

        The wheel GPCs are fed the Kalman estimates (eq. 81) when the KF is on.
        """
        est_l, est_r = self._filter(w_l, w_r)  # eq. 47-51 (eq. 81: the GPC uses the estimate)
        self.odo.step(est_r, est_l, dt)  # eq. 52-54
        xd, yd, vxd, vyd = self.tracker.update(self.odo.x, self.odo.y, dt)
        self.ref_xy = (xd, yd)
        if self.tracker.done:
            return self.hold(est_l, est_r, estimated=True)
        v, omega, _sat = iosfl.control(self.odo.x, self.odo.y, self.odo.theta, xd, yd, self.iosfl, vxd, vyd)
        ref_r, ref_l = iosfl.wheel_refs(v, omega, self.iosfl.wheel_radius, self.iosfl.wheel_separation)  # eq. 58-59
        u_max = min(bus_v, self.cfg.driver_limit_v) if bus_v > 0.0 else 0.0
        u_l = self.left.step(ref_l, est_l, u_max)
        u_r = self.right.step(ref_r, est_r, u_max)
        self.last = StepResult(u_l, u_r, ref_l, ref_r, est_l, est_r, v, omega)
        return self.last

    def hold(self, w_l: float, w_r: float, dt: float = 0.0, estimated: bool = False) -> StepResult:
        """A period with zero volts commanded (stale inputs, mission done): filters and odometry keep
        running, the reference point does not move, the controllers record that zero was applied."""
        if estimated:
            est_l, est_r = w_l, w_r
        else:
            est_l, est_r = self._filter(w_l, w_r)
            if dt > 0.0:
                self.odo.step(est_r, est_l, dt)
                self.tracker.update(self.odo.x, self.odo.y, dt, advance=False)
        self.left.hold(est_l, 0.0)
        self.right.hold(est_r, 0.0)
        self.last = StepResult(0.0, 0.0, 0.0, 0.0, est_l, est_r, 0.0, 0.0)
        return self.last


def wrap_angle(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))
