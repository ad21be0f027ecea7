"""Regenerate the example inputs from the project's own models: ``python examples/generate.py``.

- ``midg-capture.bin``: the raw byte stream a MIDG II sends while the robot drives
  ``mission.json``: the simulator's plant under motion's controller (experiments/harness.py),
  encoded by the MIDG II emulator (services/sim/emulated_devices.py, mBin framing of
  services/gps/midg.py) exactly as ``hpr up --sim --devices emulated`` serves it on its pty —
  NAV_PV and NAV_SENSOR at the GPS rate, GPS_PV and STATUS at 1 Hz.
- ``discharge.csv.gz``: ``t,voltage,current`` of battery1 at 100 Hz as io_bridge reports it (the
  sensed values: LEM chain, 10-bit ADC), driving the default loop from SOC ``DISCHARGE_SOC0`` through
  the knee to the 18 V cutoff (thesis Table 4) — the input ``hpr collapse detect`` takes.

Both are deterministic (seeded); the test suite checks the committed files decode as described.
"""

from __future__ import annotations

import csv
import gzip
import io
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DISCHARGE_SOC0 = 0.10  # a few minutes above the knee: the ANN alarm band is 7–10 % SOC (docs/models.md)
DISCHARGE_MAX_S = 900.0


def midg_capture(out: Path) -> int:
    from experiments.harness import MotionDriver, run, start_pose
    from services.motion import mission as missionmod
    from services.motion.config import MotionSection
    from services.sim.devices_bridge import send_midg
    from services.sim.emulated_devices import CaptureFile, EmulatedMidg
    from services.sim.plant import Plant, PlantConfig

    mission = missionmod.load(HERE / "mission.json")
    plant = Plant(PlantConfig().model_copy(update={**start_pose(mission), "seed": 1}))
    driver = MotionDriver(MotionSection(), mission, plant)
    midg = EmulatedMidg(port=CaptureFile(out), enu_origin=plant.frame)
    status_every = max(1, round(1.0 / plant.dt))

    class Tap:
        end_reason = None

        def on_step(self, o) -> None:
            send_midg(midg, plant, o, status_every)

        def sample(self, _o) -> dict[str, float]:
            return {}

    res = run(plant, driver, [Tap()], duration_s=1.5 * driver.ctrl.tracker.length / mission.speed_m_s + 30.0)
    midg.close()
    print(f"{out.name}: {midg.frames_sent} frames, {out.stat().st_size} bytes, {res.totals.seconds:.1f} s "
          f"({res.end_reason})", file=sys.stderr)
    return midg.frames_sent


def discharge_trace(out: Path) -> int:
    from experiments.harness import MotionDriver, run, start_pose
    from services.motion import mission as missionmod
    from services.motion.config import MotionSection
    from services.sim.plant import Plant, PlantConfig

    mission = missionmod.load()
    plant = Plant(PlantConfig().model_copy(update={**start_pose(mission), "seed": 1, "soc_battery1": DISCHARGE_SOC0}))
    driver = MotionDriver(MotionSection(), mission, plant, laps=None)
    rows: list[tuple[float, float, float]] = []

    class Tap:
        end_reason: str | None = None

        def on_step(self, o) -> None:
            rows.append((o.t_s, o.sensed_v[0], o.sensed_i[0]))
            if o.pack_v[0] < plant.pack_params[0].cutoff_v:
                self.end_reason = "cutoff"

        def sample(self, _o) -> dict[str, float]:
            return {}

    res = run(plant, driver, [Tap()], duration_s=DISCHARGE_MAX_S)
    text = io.StringIO()
    w = csv.writer(text, lineterminator="\n")
    w.writerow(["t", "voltage", "current"])
    w.writerows((f"{t:.2f}", f"{v:.4f}", f"{i:.4f}") for t, v, i in rows)
    out.write_bytes(gzip.compress(text.getvalue().encode(), mtime=0))  # mtime 0: the same bytes every time
    print(f"{out.name}: {len(rows)} samples, {rows[-1][0]:.1f} s ({res.end_reason}), {out.stat().st_size} bytes",
          file=sys.stderr)
    return len(rows)


if __name__ == "__main__":
    midg_capture(HERE / "midg-capture.bin")
    discharge_trace(HERE / "discharge.csv.gz")
