"""The robot's own drive cycle: the battery current of the whole simulated robot (plant + motion's
controller, battery only, the default mission lap after lap), recorded once at Ts = 0.01 s and shipped
with the collapse detector, which trains on its first stretch and evaluates on a later one.

The detector package reads the shipped file (``services/collapse_detector/models/drive_cycle.npz``)
instead of running the simulator: the robot's own services never import it. Regenerate after a change
to the plant or the controller with ``python -m experiments.drive_cycle``; a test checks that the
file is what this module records.

The shipped file, and the detector trained on it, were recorded before the body's mass and yaw
inertia entered the wheel dynamics (docs/sim.md "Body inertia"): ``TRAINED_ON`` pins that plant
(the motor's J_eq alone, rolling coefficient 0.0072, ideal diodes) so the detector's training stays reproducible.
Recording the current plant (``--current-plant``) means retraining the shipped model with it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from experiments.lifetime import drive
from models.body import BodyParams
from models.diode import DiodeParams
from models.robot import CONTROL_PERIOD_S
from services.sim.plant import PlantConfig

DRIVE_CYCLE_S = 240.0  # the training stretch (0–120 s) and the evaluation stretch after it (120–240 s)
# the plant the shipped drive cycle was recorded on: no body inertia, its calibration then (docs/sim.md)
TRAINED_ON = PlantConfig(body=BodyParams(inertia=False, rolling_coeff=0.0072), diodes=DiodeParams(model="ideal"))
OUT = Path(__file__).resolve().parents[1] / "services" / "collapse_detector" / "models" / "drive_cycle.npz"


def record(seconds: float, plant_config: PlantConfig = TRAINED_ON) -> np.ndarray:
    """Pack current (A, discharging positive), one sample per control period Δ, over ``seconds``."""
    res = drive("battery", seconds, record_every_s=CONTROL_PERIOD_S, plant_config=plant_config).result
    return np.asarray(res.trace["pack_i_battery1"], dtype=float)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.drive_cycle", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=DRIVE_CYCLE_S)
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--current-plant", action="store_true",
                   help="record on today's plant defaults instead of the one the shipped detector was trained on")
    args = p.parse_args(argv)
    current = record(args.seconds, PlantConfig() if args.current_plant else TRAINED_ON)
    np.savez_compressed(args.out, current_a=current, ts_s=np.float64(CONTROL_PERIOD_S))
    print(f"{args.out}: {len(current)} samples, mean {current.mean():.3f} A")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
