"""Load calibration: battery-only driving of the default mission must draw the thesis's current.

Target (thesis Table 10, models.md "Power results"): the battery alone lasts 3.069 h, i.e. a
6.6 Ah pack delivers on average 6.6 Ah / 3.069 h ≈ 2.15 A while the robot drives its mission
(eq. 83 extrapolates the SOC line to 0 %). Accepted band: 3.07 h ± 15 % → 1.87…2.53 A.

Mission: the default loop of the motion service (services/motion/missions/default.json: a 40 m ×
20 m rectangle with 4 m corner radii like the AUS parking-area path of thesis Fig. 86) at 0.6 m/s,
driven two ways:

- ``drive_with_motion``: the motion service's own controller (GPC + KF per wheel, IOSFL, thesis
  §4.3–4.4) closing the loop through this plant's encoders and simulated GPS — what ``hpr up --sim``
  runs;
- ``drive``: a simple proportional pure-pursuit (look-ahead 1.5 m) with the wheel speeds of eq. 58–59
  and a motor-voltage feed-forward from the steady state of eq. 11–12 plus a proportional speed
  correction on the encoder speed — independent of the motion code.

Calibrated numbers (services/sim/body.py and plant.py defaults), with their reasoning:
- electronics 0.45 A (≈ 10.5 W at 23 V): Arduino Mega (~0.1 A), MIDG II (~2.5 W), four current
  sensors on ±15 V, relay coils and the H-bridge logic; the laptop runs on its own battery.
- mass 22 kg (10 kg chassis, Table 1; 2 × 1 kg packs, 0.5 kg fuel cell, cylinder, supercapacitor,
  electronics), rolling-resistance coefficient and turn scrub torque tuned so that the average
  pack current of one lap is ≈ 2.15 A.
Measured with the defaults (``python -m services.sim.calibration``, one lap, battery only):
pure pursuit 2.154 A (3.06 h); motion's GPC + IOSFL 2.27 A (2.90 h; the GPC reacts to the GPS
noise, +5 %) — both within Table 10's 3.07 h ± 15 % (see docs/sim.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from services.sim.plant import Plant, PlantConfig

TARGET_A = 6.6 / 3.069  # Table 10 battery-only lifetime with the 6.6 Ah pack (Table 4)


def rounded_rectangle(length_m: float = 40.0, width_m: float = 20.0, radius_m: float = 4.0,
                      spacing_m: float = 0.25) -> list[tuple[float, float]]:
    """Closed loop (counter-clockwise, starting at the origin heading East) as dense ENU points."""
    pts: list[tuple[float, float]] = []
    r = radius_m
    straight = [(length_m - 2 * r, 0.0), (width_m - 2 * r, math.pi / 2), (length_m - 2 * r, math.pi),
                (width_m - 2 * r, 3 * math.pi / 2)]
    x, y = 0.0, 0.0
    for length, heading in straight:
        n = max(1, int(length / spacing_m))
        for k in range(n):
            pts.append((x + math.cos(heading) * length * k / n, y + math.sin(heading) * length * k / n))
        x += math.cos(heading) * length
        y += math.sin(heading) * length
        cx, cy = x - r * math.sin(heading), y + r * math.cos(heading)  # left-turn centre
        m = max(2, int(r * math.pi / 2 / spacing_m))
        for k in range(m):
            a = heading - math.pi / 2 + (math.pi / 2) * k / m
            pts.append((cx + r * math.cos(a), cy + r * math.sin(a)))
        x, y = cx + r * math.cos(heading), cy + r * math.sin(heading)
    return pts


@dataclass
class DriveResult:
    seconds: float
    distance_m: float
    mean_pack_a: float
    mean_bus_w: float
    mean_motor_w: float
    lifetime_h: float
    laps: float


def drive(plant: Plant, path: list[tuple[float, float]], speed_m_s: float = 0.6, laps: float = 1.0,
          lookahead_m: float = 1.5, kp_v_per_rad_s: float = 2.0) -> DriveResult:
    """Drive ``laps`` of the closed ``path`` with pure pursuit; returns the mean pack current etc."""
    body = plant.body
    r, track = body.p.wheel_radius_m, body.p.wheel_separation_m
    mp = plant.motors[0].params
    det = mp.R_a * mp.B_m + mp.K_b * mp.K_t
    n = len(path)
    idx = 0
    total_pts = int(laps * n)
    travelled = 0
    steps = 0
    ah0 = plant.ledger.pack_ah[0] + plant.ledger.pack_ah[1]
    e_bus = 0.0
    e_mot = 0.0
    wl_meas = wr_meas = 0.0
    while travelled < total_pts and steps < 10_000_000:
        # advance the target index to the look-ahead point
        while True:
            px, py = path[idx % n]
            if math.hypot(px - body.x, py - body.y) >= lookahead_m or travelled >= total_pts:
                break
            idx += 1
            travelled += 1
        px, py = path[idx % n]
        alpha = math.atan2(py - body.y, px - body.x) - body.theta
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        v = speed_m_s
        w = 2.0 * v * math.sin(alpha) / lookahead_m  # pure-pursuit curvature
        w_r = (2 * v + w * track) / (2 * r)  # eq. 58
        w_l = (2 * v - w * track) / (2 * r)  # eq. 59
        tl, tr = body.load_torques(w_l, w_r)
        v_l = (w_l * det + mp.R_a * tl) / mp.K_t + kp_v_per_rad_s * (w_l - wl_meas)
        v_r = (w_r * det + mp.R_a * tr) / mp.K_t + kp_v_per_rad_s * (w_r - wr_meas)
        out = plant.step(v_l, v_r)
        wl_meas, wr_meas = out.left_rad_s, out.right_rad_s
        e_bus += out.bus_v * out.load_a * plant.dt
        e_mot += (out.v_left * out.motor_left_a + out.v_right * out.motor_right_a) * plant.dt
        steps += 1
    seconds = steps * plant.dt
    ah = plant.ledger.pack_ah[0] + plant.ledger.pack_ah[1] - ah0
    mean_a = ah * 3600.0 / seconds if seconds else 0.0
    cap_ah = plant.packs[0].capacity_as / 3600.0
    return DriveResult(seconds, body.distance_m, mean_a, e_bus / seconds, e_mot / seconds,
                       cap_ah / mean_a if mean_a > 0 else math.inf, laps)


def default_mission_path() -> list[tuple[float, float]]:
    """Waypoints of the motion service's default mission (ENU metres)."""
    from services.motion.mission import load

    return [(float(e), float(n)) for e, n in load().waypoints]


def drive_with_motion(plant: Plant, max_s: float = 600.0) -> DriveResult:
    """One run of the default mission under the motion service's controller (no bus: same objects)."""
    from services.motion.config import MotionSection
    from services.motion.controller import MotionController
    from services.motion.mission import load

    ctrl = MotionController(MotionSection(), load())
    body = plant.body
    ctrl.on_position(body.x, body.y)
    zl = zr = 0.0
    ah0 = plant.ledger.pack_ah[0] + plant.ledger.pack_ah[1]
    e_bus = e_mot = 0.0
    steps = 0
    while not ctrl.done and steps < int(max_s / plant.dt):
        res = ctrl.step(zl, zr, plant.dt, plant.bus_v)
        out = plant.step(res.left_v, res.right_v)
        zl, zr = out.left_rad_s, out.right_rad_s
        if out.gps is not None and out.gps.valid:
            ctrl.on_position(out.gps.e_m, out.gps.n_m)
        e_bus += out.bus_v * out.load_a * plant.dt
        e_mot += (out.v_left * out.motor_left_a + out.v_right * out.motor_right_a) * plant.dt
        steps += 1
    seconds = steps * plant.dt
    mean_a = (plant.ledger.pack_ah[0] + plant.ledger.pack_ah[1] - ah0) * 3600.0 / seconds
    cap_ah = plant.packs[0].capacity_as / 3600.0
    return DriveResult(seconds, body.distance_m, mean_a, e_bus / seconds, e_mot / seconds,
                       cap_ah / mean_a if mean_a > 0 else math.inf, 1.0)


def main() -> None:
    rows = {}
    rows["pure_pursuit"] = drive(Plant(PlantConfig(sources="battery")), default_mission_path(), laps=1.0)
    rows["motion_gpc"] = drive_with_motion(Plant(PlantConfig(sources="battery")))
    for name, res in rows.items():
        print(json.dumps({"driver": name, "target_a": round(TARGET_A, 4),
                          **{k: round(v, 4) for k, v in res.__dict__.items()}}))


if __name__ == "__main__":
    main()
