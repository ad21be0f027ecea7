"""The robot's own drive cycle: the battery current of the whole simulated robot (plant + motion's
controller, battery only, the default mission lap after lap), recorded once at Ts = 0.01 s and shipped
with the collapse detector, which trains on its first stretch and evaluates on a later one.

The detector package reads the shipped file (``services/collapse_detector/models/drive_cycle.npz``)
instead of running the simulator: the robot's own services never import it. Regenerate after a change
to the plant or the controller with ``python -m experiments.drive_cycle``; a test checks that the
file is what this module records.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from experiments.lifetime import drive
from models.robot import CONTROL_PERIOD_S

DRIVE_CYCLE_S = 240.0  # the training stretch (0–120 s) and the evaluation stretch after it (120–240 s)
OUT = Path(__file__).resolve().parents[1] / "services" / "collapse_detector" / "models" / "drive_cycle.npz"


def record(seconds: float) -> np.ndarray:
    """Pack current (A, discharging positive), one sample per control period Δ, over ``seconds``."""
    res = drive("battery", seconds, record_every_s=CONTROL_PERIOD_S).result
    return np.asarray(res.trace["pack_i_battery1"], dtype=float)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.drive_cycle", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=DRIVE_CYCLE_S)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    current = record(args.seconds)
    np.savez_compressed(args.out, current_a=current, ts_s=np.float64(CONTROL_PERIOD_S))
    print(f"{args.out}: {len(current)} samples, mean {current.mean():.3f} A")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
