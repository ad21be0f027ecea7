"""What one delivery costs the receiving process, by how the sample reaches Python.

A publisher process puts a 200-byte payload at 1000 Hz over mutual TLS on loopback (as the services
do); a subscriber process takes it one way or another, and its CPU time (time.process_time) over the
window is divided by the samples it took. The ways:

- ``ring``: a Zenoh ring channel nobody reads (no Python per sample: the receive side's floor);
- ``callback``: zenoh-python calls a Python function on its receive thread (``indirect=False``);
- ``callback_kept``: the same, the thread keeping its Python thread state (common.bus
  ``keep_python_thread_state``) — how common.runner handles a sample when the service is idle;
- ``indirect``: zenoh-python's own Python thread calls the function (``indirect=True``);
- ``callback_queue``: a callback hands the sample to another Python thread through a queue —
  how every sample reached a service before (the loop thread);
- ``callback_kept_queue``: the same, the receive thread keeping its thread state.

Prints one JSON object as the last line: µs of subscriber CPU per sample for each way, and the
runtime setting (``ZENOH_RUNTIME``) it ran with.

    python benchmarks/delivery.py [--window 4] [--ways ring,callback_kept]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import bus, security  # noqa: E402

RATE_HZ = 1000
KEY = "bench/delivery"
WAYS = ("ring", "callback", "callback_kept", "indirect", "callback_queue", "callback_kept_queue")
PAYLOAD = json.dumps({"stamp": 1, "seq": 2, "left": 1.234, "right": 2.345, "x": [0.1] * 20}).encode()


def config(creds: Path, endpoint: str, listen: bool, identity: str):
    import zenoh

    conf = security.secure_config(creds, [endpoint] if listen else [], [] if listen else [endpoint])
    conf.pop("access_control", None)
    z = zenoh.Config.from_json5(json.dumps(conf))
    security.apply_identity(z, identity, "benchmarks/delivery.py")
    z.insert_json5("scouting/multicast/enabled", "false")
    return z


def publish(creds: Path, endpoint: str, seconds: float) -> None:
    import zenoh

    s = zenoh.open(config(creds, endpoint, True, "sim"))
    try:
        pub = s.declare_publisher(KEY)
        t0, n = time.perf_counter(), 0
        while time.perf_counter() - t0 < seconds:
            pub.put(PAYLOAD)
            n += 1
            time.sleep(max(0.0, t0 + n / RATE_HZ - time.perf_counter()))
    finally:
        s.close()


def subscribe(creds: Path, endpoint: str, way: str, window: float) -> float:
    """µs of this process's CPU per sample taken ``way``, over ``window`` seconds after a warm-up."""
    import zenoh

    s = zenoh.open(config(creds, endpoint, False, "motion"))
    taken = [0]
    q: queue.SimpleQueue = queue.SimpleQueue()

    def count(_sample) -> None:
        taken[0] += 1

    def kept_count(_sample) -> None:
        bus.keep_python_thread_state()
        taken[0] += 1

    def hand_over(sample) -> None:
        q.put(sample.payload.to_bytes())

    def kept_hand_over(sample) -> None:
        bus.keep_python_thread_state()
        q.put(sample.payload.to_bytes())

    def loop() -> None:
        while True:
            q.get()
            taken[0] += 1

    try:
        if way == "ring":  # kept referenced: a channel subscriber is undeclared when dropped
            sub = s.declare_subscriber(KEY, zenoh.handlers.RingChannel(1))
        else:
            fn = {"callback": count, "callback_kept": kept_count, "indirect": count,
                  "callback_queue": hand_over, "callback_kept_queue": kept_hand_over}[way]
            sub = s.declare_subscriber(KEY, zenoh.handlers.Callback(fn, indirect=way == "indirect"))
            if way.endswith("_queue"):
                threading.Thread(target=loop, daemon=True).start()
        time.sleep(2.0)  # linked and warm
        c0, n0, t0 = time.process_time(), taken[0], time.monotonic()
        time.sleep(window)
        c1, n1, t1 = time.process_time(), taken[0], time.monotonic()
        n = RATE_HZ * (t1 - t0) if way == "ring" else n1 - n0
        if way == "ring" and sub.try_recv() is None:
            raise SystemExit("ring: no sample arrived")
        return 1e6 * (c1 - c0) / max(n, 1)
    finally:
        s.close()


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--window", type=float, default=4.0, help="seconds measured per way")
    p.add_argument("--ways", default=",".join(WAYS), help="comma-separated subset of " + ", ".join(WAYS))
    p.add_argument("--role", choices=("pub", "sub"), help=argparse.SUPPRESS)
    p.add_argument("--creds", help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    p.add_argument("--way", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.role == "pub":
        publish(Path(a.creds), a.endpoint, a.window + 4.0)
        return
    if a.role == "sub":
        print(json.dumps(subscribe(Path(a.creds), a.endpoint, a.way, a.window)))
        return
    ways = [w for w in a.ways.split(",") if w]
    if unknown := sorted(set(ways) - set(WAYS)):
        raise SystemExit(f"--ways: unknown {', '.join(unknown)} (known: {', '.join(WAYS)})")
    result: dict[str, float | str] = {}
    with tempfile.TemporaryDirectory(prefix="hpr-delivery-") as tmp:
        creds = Path(tmp) / "credentials"
        security.provision(creds, identities=("sim", "motion"), days=security.CERT_DAYS_THROWAWAY)
        for way in ways:
            with socket.socket() as sk:
                sk.bind(("127.0.0.1", 0))
                endpoint = f"tls/127.0.0.1:{sk.getsockname()[1]}"
            common = [sys.executable, __file__, "--creds", str(creds), "--endpoint", endpoint,
                      "--window", str(a.window)]
            pub = subprocess.Popen([*common, "--role", "pub"], cwd=ROOT)
            try:
                time.sleep(0.5)  # listening before the subscriber connects
                out = subprocess.run([*common, "--role", "sub", "--way", way], cwd=ROOT, capture_output=True,
                                     text=True, timeout=a.window + 60, check=True).stdout
                result[f"{way}_us"] = round(json.loads(out.strip().splitlines()[-1]), 1)
            finally:
                pub.wait(a.window + 30)
    result["zenoh_runtime"] = os.environ.get("ZENOH_RUNTIME", bus.ZENOH_RUNTIME)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
