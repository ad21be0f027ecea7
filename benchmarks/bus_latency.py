"""Bus round trip between two processes: a WheelSpeeds out, a MotorCommand back.

The echo side is a real runner service (typed subscription → service loop → typed publisher);
the raw comparison echoes the same bytes with plain zenoh-python on both ends. Prints one JSON
object as the last line: p50_us, p99_us, raw_p50_us, raw_p99_us, overhead_p50.

    python benchmarks/bus_latency.py [--n 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import bus, keys  # noqa: E402
from common import config as cfgmod  # noqa: E402
from common.messages import MotorCommand, WheelSpeeds  # noqa: E402
from common.runner import ServiceContext, ServiceDef, run  # noqa: E402

RAW_PING = "bench/raw/ping"
RAW_PONG = "bench/raw/pong"


def echo_main(ctx: ServiceContext) -> None:
    cmd = ctx.publisher(keys.MOTOR_CMD)

    def on_wheels(msg: WheelSpeeds, _key: str) -> None:
        cmd.put(MotorCommand(stamp=msg.stamp, seq=0, left_v=msg.left_rad_s * 0.5, right_v=msg.right_rad_s * 0.5,
                             answers_seq=msg.seq, answers_step=msg.step))

    ctx.subscribe(keys.WHEELS, on_wheels)
    pong = ctx.session.declare_publisher(RAW_PONG)
    ctx.session.declare_subscriber(RAW_PING, lambda s: pong.put(s.payload))


def echo(rendezvous: str) -> int:
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', 'robot.id="bench"'])
    return run(ServiceDef(name="bench_echo", main=echo_main, reads=(keys.WHEELS,), writes=(keys.MOTOR_CMD,)), cfg)


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def measure(n: int, rendezvous: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen([sys.executable, __file__, "--echo", rendezvous], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = bus.open_session(None, rendezvous)
    try:
        if not bus.wait_for_liveliness(session, keys.health_token("bench", "bench_echo"), 20):
            raise SystemExit("echo service did not come up")
        b = bus.Bus(session, "bench")
        got = threading.Event()
        b.subscribe(keys.MOTOR_CMD, lambda _m, _k: got.set())
        pub = b.publisher(keys.WHEELS)
        raw_got = threading.Event()
        session.declare_subscriber(RAW_PONG, lambda _s: raw_got.set())
        raw_pub = session.declare_publisher(RAW_PING)
        time.sleep(0.5)
        typed, raw = [], []
        for i in range(n + 100):
            msg = WheelSpeeds(stamp=i + 1, seq=0, left_rad_s=6.5, right_rad_s=6.4, left_counts=42, right_counts=41,
                              dt_s=0.01, step=i)
            # alternate which goes first so neither pays the other's cache/thread wake-up costs
            for which in ((0, 1) if i % 2 else (1, 0)):
                if which == 0:
                    got.clear()
                    t0 = time.perf_counter_ns()
                    pub.put(msg)
                    if not got.wait(1.0):
                        raise SystemExit(f"no answer to ping {i}")
                    t1 = time.perf_counter_ns()
                else:
                    payload = bus.encode(msg)
                    raw_got.clear()
                    t2 = time.perf_counter_ns()
                    raw_pub.put(payload)
                    if not raw_got.wait(1.0):
                        raise SystemExit(f"no raw answer to ping {i}")
                    t3 = time.perf_counter_ns()
            if i >= 100:  # warm-up discarded
                typed.append((t1 - t0) / 1000)
                raw.append((t3 - t2) / 1000)
        b.close()
    finally:
        session.close()
        child.terminate()
        child.wait(10)
    p50, raw_p50 = statistics.median(typed), statistics.median(raw)
    return {"n": n, "p50_us": round(p50, 1), "p99_us": round(percentile(typed, 0.99), 1),
            "raw_p50_us": round(raw_p50, 1), "raw_p99_us": round(percentile(raw, 0.99), 1),
            "overhead_p50": round(p50 / raw_p50, 2)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--echo", metavar="RENDEZVOUS")
    a = p.parse_args()
    if a.echo:
        sys.exit(echo(a.echo))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    print(json.dumps(measure(a.n, f"tcp/127.0.0.1:{port}")))


if __name__ == "__main__":
    main()
