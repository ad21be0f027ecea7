"""Closed-loop simulation for the motion experiments (no bus): two PMDC wheel motors
(``services/sim/motor.py``, exact ZOH, thesis Table 13 parameters referred to the wheel), the
differential-drive kinematics of eq. 52–54 integrated exactly over each step, an encoder model
(4096 counts/rev quantisation over Δ plus Gaussian speed noise, models.md "Robot") and a GPS position
at ``gps_hz`` (10 Hz by default) with white noise (σ = 0.3 m per axis by default, as the sim's
MIDG model), driving :class:`MotionController`.

Energy is the electrical energy the two armatures take from the bus, E = Σ ∫ v_a·i_a dt (exact
under ZOH: the mean current over each step), split into drawn (positive) and regenerated parts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from models.motor import PMDCMotor
from services.motion.config import MotionSection
from services.motion.controller import MotionController
from services.motion.iosfl import Odometry
from services.motion.mission import Mission

COUNTS_PER_REV = 4096  # 1024 pulses/rev ×4 decoding (models.md "Robot")


@dataclass
class Trace:
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    ref_x: list[float] = field(default_factory=list)
    ref_y: list[float] = field(default_factory=list)
    cross_track: list[float] = field(default_factory=list)
    right_ref: list[float] = field(default_factory=list)
    right_meas: list[float] = field(default_factory=list)
    right_est: list[float] = field(default_factory=list)
    right_true: list[float] = field(default_factory=list)
    left_v: list[float] = field(default_factory=list)
    right_v: list[float] = field(default_factory=list)
    energy_j: float = 0.0
    regen_j: float = 0.0
    peak_current_a: float = 0.0
    done: bool = False
    duration_s: float = 0.0


def run_mission(cfg: MotionSection, mission: Mission, noise_rad_s: float = 0.0, gps_noise_m: float = 0.3,
                gps_hz: float = 10.0, bus_v: float = 24.0, seed: int = 1, t_max_s: float | None = None,
                record_every: int = 10) -> Trace:
    """Drive ``mission`` from its first point, heading along the first segment; deterministic per seed."""
    rng = np.random.default_rng(seed)
    dt = cfg.dt_s
    ctrl = MotionController(cfg, mission)
    ml, mr = PMDCMotor(ctrl.params, dt), PMDCMotor(ctrl.params, dt)
    p0, p1 = mission.waypoints[0], mission.waypoints[1]
    body = Odometry(x=float(p0[0]), y=float(p0[1]), theta=math.atan2(p1[1] - p0[1], p1[0] - p0[0]),
                    r=cfg.iosfl.wheel_radius_m, L=cfg.iosfl.wheel_separation_m)
    ctrl.odo.theta = body.theta  # the robot is placed at the start facing the path
    ctrl.on_position(body.x, body.y)
    q = 2.0 * math.pi / COUNTS_PER_REV
    gps_every = max(1, int(round(1.0 / (gps_hz * dt))))
    t_end = t_max_s if t_max_s is not None else 1.5 * ctrl.tracker.length / mission.speed_m_s + 30.0
    tr = Trace()
    u_l = u_r = 0.0
    steps = int(t_end / dt)
    angle_l = angle_r = 0.0
    counts_l = counts_r = 0
    for k in range(steps):
        # plant: the voltages computed last step are held over this one (ZOH)
        w_l, _ = ml.step(u_l)
        w_r, _ = mr.step(u_r)
        for m, u in ((ml, u_l), (mr, u_r)):
            p = u * m.mean_current * dt
            if p >= 0:
                tr.energy_j += p
            else:
                tr.regen_j -= p
            tr.peak_current_a = max(tr.peak_current_a, abs(m.current))
        body.step(w_r, w_l, dt)
        # sensors
        angle_l += w_l * dt
        angle_r += w_r * dt
        new_l, new_r = math.floor(angle_l / q), math.floor(angle_r / q)
        z_l = (new_l - counts_l) * q / dt
        z_r = (new_r - counts_r) * q / dt
        if noise_rad_s > 0:
            z_l += rng.normal(0.0, noise_rad_s)
            z_r += rng.normal(0.0, noise_rad_s)
        counts_l, counts_r = new_l, new_r
        if k % gps_every == 0:
            ex, ey = (rng.normal(0.0, gps_noise_m, 2) if gps_noise_m > 0 else (0.0, 0.0))
            ctrl.on_position(body.x + ex, body.y + ey)
        res = ctrl.step(z_l, z_r, dt, bus_v)
        u_l, u_r = res.left_v, res.right_v
        if k % record_every == 0:
            tr.t.append((k + 1) * dt)
            tr.x.append(body.x)
            tr.y.append(body.y)
            tr.ref_x.append(ctrl.ref_xy[0])
            tr.ref_y.append(ctrl.ref_xy[1])
            tr.cross_track.append(ctrl.tracker.project(body.x, body.y)[1])
            tr.right_ref.append(res.right_ref)
            tr.right_meas.append(z_r)
            tr.right_est.append(res.right_est)
            tr.right_true.append(w_r)
            tr.left_v.append(u_l)
            tr.right_v.append(u_r)
        if ctrl.done:
            tr.done = True
            tr.duration_s = (k + 1) * dt
            break
    else:
        tr.duration_s = steps * dt
    return tr
