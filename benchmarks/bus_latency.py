"""Bus round trip between two processes: a WheelSpeeds out, a MotorCommand back.

The echo side is a real runner service (typed subscription → service loop → typed publisher);
the raw comparison echoes the same bytes with plain zenoh-python on both ends. Prints one JSON
object as the last line: p50_us, p99_us, raw_p50_us, raw_p99_us, overhead_p50.

``--secure`` runs both ends as a robot does (docs/security.md): throwaway mutual-TLS credentials,
access control on, the echo with the motion identity and this side with the operator's.

    python benchmarks/bus_latency.py [--n 2000] [--secure]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.wake import reference_loop_us  # noqa: E402
from common import bus, keys, security  # noqa: E402
from common import config as cfgmod  # noqa: E402
from common.messages import MotorCommand, WheelSpeeds  # noqa: E402
from common.runner import ServiceContext, ServiceDef, run  # noqa: E402

RAW_PING = "bench/raw/ping"
RAW_PONG = keys.MOTOR_CMD.key("benchraw")  # a key the motion identity may publish (same ACL path as typed)
ECHO = "motion"  # the echo plays motion's part: its identity under --secure


def echo_main(ctx: ServiceContext) -> None:
    cmd = ctx.publisher(keys.MOTOR_CMD)

    def on_wheels(msg: WheelSpeeds, _key: str) -> None:
        cmd.put(MotorCommand(stamp=msg.stamp, seq=0, left_v=msg.left_rad_s * 0.5, right_v=msg.right_rad_s * 0.5,
                             answers_seq=msg.seq, answers_step=msg.step))

    ctx.subscribe(keys.WHEELS, on_wheels)
    pong = ctx.session.declare_publisher(RAW_PONG)
    ctx.session.declare_subscriber(RAW_PING, lambda s: pong.put(s.payload))


def echo(rendezvous: str, zenoh_config: str | None) -> int:
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', 'robot.id="bench"'])
    defn = ServiceDef(name=ECHO, main=echo_main, reads=(keys.WHEELS,), writes=(keys.MOTOR_CMD,))
    return run(defn, cfg, zenoh_config=zenoh_config)


def secure_config(tmp: Path, rendezvous: str) -> Path:
    creds = tmp / "credentials"
    security.provision(creds, identities=(ECHO, security.OPERATOR), days=security.CERT_DAYS_THROWAWAY)
    tls = rendezvous.replace("tcp/", "tls/", 1)
    return security.write_config(tmp / "zenoh.json5", security.secure_config(creds, [tls, "tls/127.0.0.1:0"], [tls]))


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def measure(n: int, rendezvous: str, zenoh_config: Path | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    extra = ["--zenoh-config", str(zenoh_config)] if zenoh_config else []
    child = subprocess.Popen([sys.executable, __file__, "--echo", rendezvous, *extra], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = bus.open_session(zenoh_config, rendezvous)
    try:
        if not bus.wait_for_liveliness(session, keys.health_token("bench", ECHO), 20):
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
    return {"n": n, "secure": zenoh_config is not None, "p50_us": round(p50, 1),
            "p99_us": round(percentile(typed, 0.99), 1),
            "raw_p50_us": round(raw_p50, 1), "raw_p99_us": round(percentile(raw, 0.99), 1),
            "overhead_p50": round(p50 / raw_p50, 2), "reference_loop_us": reference_loop_us()}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--echo", metavar="RENDEZVOUS")
    p.add_argument("--secure", action="store_true", help="mutual TLS identities and access control, as on the robot")
    p.add_argument("--zenoh-config", help=argparse.SUPPRESS)  # the echo child's, under --secure
    a = p.parse_args()
    if a.echo:
        sys.exit(echo(a.echo, a.zenoh_config))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rendezvous = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="hpr-bench-") as tmp:
        zconf = secure_config(Path(tmp), rendezvous) if a.secure else None
        print(json.dumps(measure(a.n, rendezvous, zconf)))


if __name__ == "__main__":
    main()
