"""What the operator's side costs beside a running `hpr up --sim` (docs/security.md): how fast an oversized
or too-deep query is refused, and how long `hpr power status` takes to answer with no environment at all
(it finds the run's record) and to say it sees no robot (another robot id).

1. ``--queries`` round trips each of a 30 MiB request and a 10 000-bracket request to ``power_manager/cmd``
   as the operator (the run's own credentials): the error reply's latency, p50 and max, in ms; and, as
   the floor of moving those bytes at all, the same requests to a queryable of this process (a second
   session through the run's router) that answers without looking at them. The refusal's own cost is
   the difference.
2. ``--runs`` times ``hpr power status`` as a user types it (no ZENOH_CONFIG, no HPR_CONFIG), for the
   running robot and for a robot id nobody runs: wall seconds from exec to exit, median and max.

    python benchmarks/operator_tools.py [--queries 20] [--runs 5]

Last line of stdout: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import bus, keys  # noqa: E402
from tests.conftest import free_port  # noqa: E402


def timed_cli(*args: str) -> tuple[float, int, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("ZENOH_CONFIG", "HPR_CONFIG", "HPR_RENDEZVOUS")}
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "common.cli", *args], cwd=ROOT, capture_output=True, env=env,
                         timeout=60, text=True)
    return time.monotonic() - t0, res.returncode, res.stderr


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--runs", type=int, default=5)
    a = p.parse_args()
    rendezvous = f"tcp/127.0.0.1:{free_port()}"
    robot = f"bo{os.getpid()}"
    run_dir = Path(tempfile.mkdtemp(prefix="bench-operator-"))
    proc = subprocess.Popen([sys.executable, "-m", "common.cli", "up", "--sim", "--sources", "battery", "--speed",
                             "1.0", "--duration", "600", "--rendezvous", rendezvous, "--robot", robot, "--quiet",
                             "--run-dir", str(run_dir)], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    out: dict = {}
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "zenoh-client.json5").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        op = None
        while op is None and time.monotonic() < deadline:  # the router listens a moment after the file exists
            try:
                op = bus.open_session(run_dir / "zenoh-client.json5", identity="operator")
            except Exception:
                time.sleep(0.5)
        assert op is not None, "no router"
        echo = bus.open_session(run_dir / "zenoh-client.json5", identity="operator")
        floor_key = f"hpr/{robot}/bench/echo"
        qy = echo.declare_queryable(floor_key, lambda q: q.reply_err(b'{"error": "floor"}'))
        try:
            assert bus.wait_for_liveliness(op, keys.health_token(robot, "power_manager"), 90), "no power_manager"
            key = keys.query_key(robot, "power_manager", "cmd")
            for name, payload in (("oversized_30MiB", b"{" + b" " * (30 << 20) + b"}"),
                                  ("deep_10000", b"[" * 10_000)):
                for label, k in (("refused", key), ("floor", floor_key)):
                    lat = []
                    for _ in range(a.queries):
                        t0 = time.perf_counter()
                        replies = list(op.get(k, payload=payload, timeout=10.0))
                        lat.append((time.perf_counter() - t0) * 1e3)
                        assert replies and replies[0].err is not None, (label, "not refused")
                    out[f"{name}_{label}_ms_p50"] = round(statistics.median(lat), 2)
                    out[f"{name}_{label}_ms_max"] = round(max(lat), 2)
        finally:
            qy.undeclare()
            echo.close()
            op.close()
        for label, who in (("found", robot), ("not_found", "nobody")):
            times = []
            for _ in range(a.runs):
                dt, rc, err = timed_cli("power", "status", "--robot", who, "--rendezvous", rendezvous)
                assert rc == (0 if who == robot else 2), (label, rc, err)
                times.append(dt)
            out[f"power_status_{label}_s_median"] = round(statistics.median(times), 2)
            out[f"power_status_{label}_s_max"] = round(max(times), 2)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    out["load_average"] = round(os.getloadavg()[0], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
