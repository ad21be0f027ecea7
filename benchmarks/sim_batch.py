"""Thesis grid of full discharges (collapse detector training data, thesis §4.1 / Table 8), vectorised.

4 shapes (constant, square, sine, triangle) × 1…10 A × 0.01, 0.1, 1, 10, 100, 1000 Hz = 240 profiles,
each from SOC 1 to the pack cutoff at Δ = 0.01 s, through ``models.battery.discharge_batch`` (the
batch API) fed with step-average currents from ``loads.GridSampler`` (one period per
profile, tiled).
Prints one JSON object (last line): profiles, seconds (wall), plus cpu_seconds (this process's CPU time:
the machine is shared, so wall time depends on the others' load), profile_steps, ns_per_profile_step.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.battery import discharge_batch  # noqa: E402
from models.robot import CONTROL_PERIOD_S  # noqa: E402
from services.sim.loads import GridSampler, thesis_grid  # noqa: E402

DT = CONTROL_PERIOD_S
CHUNK = 16384


def main() -> None:
    profiles = thesis_grid()
    t0 = time.perf_counter()
    c0 = time.process_time()
    sampler = GridSampler(profiles, DT)

    def chunks():
        start = 0
        while True:
            yield sampler(start, CHUNK)
            start += CHUNK

    res = discharge_batch(chunks(), DT, record=False)
    seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0
    steps = int(res.end_step.sum())
    runtime_h = res.runtime_s(DT) / 3600.0
    ok = bool(res.reached_cutoff.all())
    print(f"# {len(profiles)} discharges, {steps:,} profile-steps, all reached cutoff: {ok};"
          f" runtime 1 A constant {runtime_h[0]:.2f} h, 10 A constant {runtime_h[54]:.3f} h", file=sys.stderr)
    print(json.dumps({"profiles": len(profiles), "seconds": round(seconds, 3), "cpu_seconds": round(cpu, 3),
                      "profile_steps": steps,
                      "ns_per_profile_step": round(seconds / steps * 1e9, 1),
                      "all_reached_cutoff": bool(res.reached_cutoff.all())}))


if __name__ == "__main__":
    main()
