"""Load calibration: battery-only driving of the default mission must draw the thesis's current.

Target (thesis Table 10, docs/models.md "Power results"): the battery alone lasts 3.069 h, i.e. a
6.6 Ah pack (Table 4) delivers on average 6.6 Ah / 3.069 h ≈ 2.15 A while the robot drives its
mission (eq. 83 extrapolates the SOC line to 0 %). Accepted band: 3.07 h ± 15 % → 1.87…2.53 A.

Mission: the default loop of the motion service (services/motion/missions/default.json: a 40 m ×
20 m rectangle with 4 m corner radii like the AUS parking-area path of thesis Fig. 86) at 0.6 m/s,
driven two ways through :func:`experiments.harness.run`:

- :func:`drive_with_motion`: the motion service's own controller (GPC + KF per wheel, IOSFL, thesis
  §4.3–4.4) closing the loop through the plant's encoders and simulated GPS — what ``hpr up --sim``
  runs;
- :func:`drive`: a simple proportional pure pursuit (look-ahead 1.5 m) with the wheel speeds of
  eq. 58–59 and a motor-voltage feed-forward from the steady state of eq. 11–12 plus a proportional
  speed correction on the encoder speed — independent of the motion code.

Calibrated numbers (models/body.py and services/sim/plant.py defaults), with their reasoning:
- electronics 0.45 A (≈ 10.5 W at 23 V): Arduino Mega (~0.1 A), MIDG II (~2.5 W), four current
  sensors on ±15 V, relay coils and the H-bridge logic; the laptop runs on its own battery.
- mass 22 kg (10 kg chassis, Table 1; 2 × 1 kg packs, 0.5 kg fuel cell, cylinder, supercapacitor,
  electronics), rolling-resistance coefficient 0.0072 and turn scrub torque tuned so that the
  average pack current of one lap is within 2.15 A ± 15 % under both drivers (they differ by
  ≈ 0.07 A since the wheel loops are designed on the body's inertia: docs/sim.md).
``python -m experiments.calibration`` prints one JSON line per driver; docs/sim.md has the numbers.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from experiments.harness import MotionDriver, RunResult, run
from models.lifetime import lifetime_from_slope
from services.motion.config import MotionSection
from services.motion.mission import load as load_mission
from services.sim.plant import Plant, PlantConfig, PlantOutputs

TARGET_A = 6.6 / 3.069  # Table 10 battery-only lifetime with the 6.6 Ah pack (Table 4)


@dataclass
class DriveResult:
    seconds: float
    distance_m: float
    mean_pack_a: float
    mean_bus_w: float
    mean_motor_w: float
    lifetime_h: float
    laps: float


class PurePursuit:
    """Pure pursuit on the true pose with a steady-state motor feed-forward (eq. 11–12 at dω/dt = 0,
    di/dt = 0: v = (ω·(R_a·B_m + K_b·K_t) + R_a·τ_load)/K_t) plus a proportional correction on the
    encoder speed; done after ``laps`` of the closed ``path``."""

    def __init__(self, plant: Plant, path: list[tuple[float, float]], speed_m_s: float = 0.6, laps: float = 1.0,
                 lookahead_m: float = 1.5, kp_v_per_rad_s: float = 2.0) -> None:
        self.plant = plant
        self.path = path
        self.speed = speed_m_s
        self.lookahead = lookahead_m
        self.kp = kp_v_per_rad_s
        self.total_pts = int(laps * len(path))
        self.idx = 0
        self.travelled = 0
        self.done = False

    def command(self, out: PlantOutputs) -> tuple[float, float]:
        body = self.plant.body
        path, n = self.path, len(self.path)
        while True:  # advance the target index to the look-ahead point
            px, py = path[self.idx % n]
            if math.hypot(px - body.x, py - body.y) >= self.lookahead or self.travelled >= self.total_pts:
                break
            self.idx += 1
            self.travelled += 1
        if self.travelled >= self.total_pts:
            self.done = True
        alpha = math.atan2(py - body.y, px - body.x) - body.theta
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        r, track = body.p.wheel_radius_m, body.p.wheel_separation_m
        v = self.speed
        w = 2.0 * v * math.sin(alpha) / self.lookahead  # pure-pursuit curvature
        w_r = (2 * v + w * track) / (2 * r)  # eq. 58
        w_l = (2 * v - w * track) / (2 * r)  # eq. 59
        mp = self.plant.drive.params
        det = mp.R_a * mp.B_m + mp.K_b * mp.K_t
        tl, tr = body.load_torques(w_l, w_r)
        v_l = (w_l * det + mp.R_a * tl) / mp.K_t + self.kp * (w_l - out.left_rad_s)
        v_r = (w_r * det + mp.R_a * tr) / mp.K_t + self.kp * (w_r - out.right_rad_s)
        return v_l, v_r

    def sample(self, out: PlantOutputs) -> dict[str, float]:
        return {}


def drive_result(plant: Plant, res: RunResult, laps: float) -> DriveResult:
    """Means over the run; the lifetime is eq. 83 at the mean pack current (slope −Ī/C per hour)."""
    tot = res.totals
    seconds = tot.seconds
    mean_a = (tot.pack_ah[0] + tot.pack_ah[1]) * 3600.0 / seconds if seconds else 0.0
    cap_ah = plant.packs[0].capacity_as / 3600.0
    life = lifetime_from_slope(-mean_a / cap_ah)
    return DriveResult(seconds, tot.distance_m, mean_a, tot.bus_j / seconds,
                       (tot.motor_drawn_j - tot.motor_regen_j) / seconds, math.inf if life is None else life, laps)


def drive(plant: Plant, path: list[tuple[float, float]], speed_m_s: float = 0.6, laps: float = 1.0,
          lookahead_m: float = 1.5, kp_v_per_rad_s: float = 2.0, max_s: float = 3600.0) -> DriveResult:
    """Drive ``laps`` of the closed ``path`` with pure pursuit; returns the mean pack current etc."""
    driver = PurePursuit(plant, path, speed_m_s, laps, lookahead_m, kp_v_per_rad_s)
    return drive_result(plant, run(plant, driver, duration_s=max_s * laps, record_every_s=10.0), laps)


def default_mission_path() -> list[tuple[float, float]]:
    """Waypoints of the motion service's default mission (ENU metres)."""
    return [(float(e), float(n)) for e, n in load_mission().waypoints]


def drive_with_motion(plant: Plant, max_s: float = 600.0) -> DriveResult:
    """One run of the default mission under the motion service's controller (no bus: same objects)."""
    driver = MotionDriver(MotionSection(), load_mission(), plant)
    return drive_result(plant, run(plant, driver, duration_s=max_s, record_every_s=10.0), 1.0)


def main() -> None:
    rows = {"pure_pursuit": drive(Plant(PlantConfig(sources="battery")), default_mission_path(), laps=1.0),
            "motion_gpc": drive_with_motion(Plant(PlantConfig(sources="battery")))}
    for name, res in rows.items():
        print(json.dumps({"driver": name, "target_a": round(TARGET_A, 4),
                          **{k: round(v, 4) for k, v in res.__dict__.items()}}))


if __name__ == "__main__":
    main()
