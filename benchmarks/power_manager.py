"""Benchmark of the power manager's hot paths (pure logic, no bus).

- on_power: µs per 100 Hz PowerSample (validation of plausibility, eq. 82 for both packs, accounts,
  hydrogen, lifetime fit, sequencer) — the service must stay far below the 10 ms period;
- state save: ms per atomic write (temp file + fsync + os.replace + directory fsync);
- status/state: µs to build one power/state message.

Prints ONE JSON object as the last line. Run: python benchmarks/power_manager.py
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.messages import PowerSample, RelayState, SourceReading  # noqa: E402
from services.power_manager.config import PowerManagerConfig  # noqa: E402
from services.power_manager.manager import PowerManager  # noqa: E402
from services.power_manager.state_store import StateStore  # noqa: E402

N = 50_000


def samples(n: int) -> list[PowerSample]:
    out = []
    for k in range(n):
        i = 2.0 + 1.5 * ((k * 37) % 100) / 100
        out.append(PowerSample(stamp=(k + 1) * 10_000_000, seq=k, bus_v=23.5 - 0.05 * i, load_a=i + 1.0,
                               battery1=SourceReading(voltage=23.5, current=i),
                               battery2=SourceReading(voltage=24.6, current=0.0),
                               supercap=SourceReading(voltage=23.4, current=-0.1),
                               fuel_cell=SourceReading(voltage=25.0, current=1.1)))
    return out


def main() -> None:
    mgr = PowerManager(PowerManagerConfig(initial_soc=1.0, configuration="battery+sc+fc"))
    mgr.start(0)
    mgr.on_relays(RelayState(stamp=1, seq=0, battery1=True, battery2=False, supercap=True, fuel_cell=True))
    data = samples(N)
    t0 = time.perf_counter()
    for s in data:
        mgr.on_power(s)
    on_power_us = (time.perf_counter() - t0) / N * 1e6

    t0 = time.perf_counter()
    for k in range(2000):
        mgr.state(k)
    state_us = (time.perf_counter() - t0) / 2000 * 1e6

    with tempfile.TemporaryDirectory() as d:
        store = StateStore(d)
        st = mgr.stored(time.time_ns(), 0)
        times = []
        for _ in range(100):
            t = time.perf_counter()
            store.save(st)
            times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    print(json.dumps({
        "benchmark": "power_manager",
        "samples": N,
        "on_power_us_per_sample": round(on_power_us, 2),
        "on_power_share_of_10ms_period": round(on_power_us / 10_000, 5),
        "state_message_us": round(state_us, 2),
        "state_save_ms_median": round(statistics.median(times), 3),
        "state_save_ms_p99": round(times[int(0.99 * (len(times) - 1))], 3),
        "soc_battery1_after": round(mgr.packs["battery1"].soc, 6),
        "lifetime_h": None if mgr.lifetime_h() is None else round(mgr.lifetime_h(), 3),
    }))


if __name__ == "__main__":
    main()
