"""What the same work costs right after a 10 ms sleep: the machine's price of waking up at 100 Hz.

A service at real time runs its step once every 10 ms and sleeps in between; in lockstep the same
steps run back to back. This measures one fixed piece of work three ways, as CPU time of the calling
thread (``time.thread_time_ns``, so waiting is not counted):

- ``back_to_back``: calls one after another (a warm CPU, as in a lockstep run);
- ``after_sleep``: each call after ``time.sleep(0.01)`` (as in a 1x run);
- ``after_spin``: each call after 10 ms of busy waiting (awake, but the same gap).

The work is a pure-Python loop, a typed message's encode and decode (common.bus), and a Zenoh put
with nobody subscribed (zenoh's own code, no Python, no send). Prints one JSON object as the last
line: µs per call for each way and work, and the after-sleep / back-to-back ratio of each.

    python benchmarks/wake.py [--n 300]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import bus  # noqa: E402
from common.messages import PowerSample, SourceReading  # noqa: E402

GAP_S = 0.01  # one 100 Hz step (thesis §4.3's 10 ms sample time)


def python_loop() -> int:
    s = 0
    for i in range(2000):
        s += i
    return s


def per_call_us(fn: Callable[[], object], n: int, gap: str) -> float:
    """Median CPU µs of ``fn`` over ``n`` calls, each after ``gap`` (none, sleep or spin)."""
    times = []
    for _ in range(n):
        if gap == "sleep":
            time.sleep(GAP_S)
        elif gap == "spin":
            end = time.perf_counter() + GAP_S
            while time.perf_counter() < end:
                pass
        t0 = time.thread_time_ns()
        fn()
        times.append(time.thread_time_ns() - t0)
    times.sort()
    return times[len(times) // 2] / 1000


def reference_loop_us(n: int = 300) -> float:
    """This machine's speed now: µs of :func:`python_loop` back to back (median). The other benchmarks print
    it as ``reference_loop_us``: a shared VM's speed varies from hour to hour (62 µs one day, 123 the next
    here), and a CPU share measured on a slow hour is read against it."""
    per_call_us(python_loop, 50, "none")  # warm up
    return per_call_us(python_loop, n, "none")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=300, help="calls per way and work")
    a = p.parse_args()
    import zenoh

    source = SourceReading(voltage=24.1, current=1.2)
    sample = PowerSample(stamp=1, seq=1, bus_v=24.1, load_a=2.2, battery1=source, battery2=source, supercap=source,
                         fuel_cell=source, motor_left_a=1.0, motor_right_a=1.1)
    payload = bus.encode(sample)
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        pub = session.declare_publisher("bench/wake")
        works: dict[str, Callable[[], object]] = {
            "python_loop": python_loop,
            "encode_decode": lambda: bus.decode(PowerSample, bus.encode(sample), ""),
            "zenoh_put": lambda: pub.put(payload),
        }
        result: dict[str, float] = {}
        for name, fn in works.items():
            for _ in range(50):  # warm-up
                fn()
            for gap, label in (("none", "back_to_back"), ("sleep", "after_sleep"), ("spin", "after_spin")):
                result[f"{name}_{label}_us"] = round(per_call_us(fn, a.n, gap), 2)
            ratio = result[f"{name}_after_sleep_us"] / result[f"{name}_back_to_back_us"]
            result[f"{name}_sleep_ratio"] = round(ratio, 2)
    finally:
        session.close()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
