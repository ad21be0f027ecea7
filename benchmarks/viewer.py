"""Viewer benchmark: the whole stack at 1x with and without the Foxglove viewer, one real Foxglove client
(@foxglove/ws-protocol under Node, tests/foxglove_client) subscribed to every channel.

1. `hpr up --sim --speed 1.0` alone: the sensor-to-command latency (each io/wheels sample to the motion/cmd
   answering it, as benchmarks/stack.py's observer probe sees it).
2. The same with `--view PORT` and the client subscribed to everything: the latency again, the viewer's CPU
   (utime + stime from /proc over the window, % of one core), the messages it forwarded per second and
   what was dropped (its hand-off queue and the per-client backlog reports), from its diagnostics.

With ``--pairs N`` the two runs alternate N times (a shared machine's load drifts; interleaving puts the
drift on both sides) and the figures are medians over the runs, every run listed in ``runs``.

Prints one JSON object as the last line: cpu_percent, messages_per_s, client_messages_per_s, dropped,
latency_p99_us_with_viewer, latency_p99_us_without (and the p50s).

    python benchmarks/viewer.py [--window 20] [--pairs 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from stack import LatencyProbe, cpu_seconds, free_rendezvous, pid_of, up  # noqa: E402

from common import bus, keys  # noqa: E402
from common import messages as m  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from tests.foxglove_ws import FoxgloveWsClient  # noqa: E402

WARMUP_S = 8.0  # past start-up (imports, model load), as benchmarks/stack.py


def run(window_s: float, view: bool) -> dict:
    rendezvous = free_rendezvous()
    robot = f"bv{os.getpid()}{int(view)}"
    port = free_port()
    proc = up(rendezvous, robot, "--speed", "1.0", "--duration", str(window_s + 40),
              *(["--view", str(port)] if view else []))
    s = bus.open_session(None, rendezvous)
    b = bus.Bus(s, robot)
    probe = LatencyProbe(b)
    diags: list[m.Diagnostics] = []
    b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="viewer")
    client = None
    out: dict = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and pid_of(robot, "sim") is None:
            time.sleep(0.2)
        pid = None
        if view:
            while time.monotonic() < deadline and (pid := pid_of(robot, "viewer")) is None:
                time.sleep(0.2)
            while time.monotonic() < deadline:
                try:
                    client = FoxgloveWsClient(f"ws://127.0.0.1:{port}")
                    client.wait_for(lambda evs: any(e["ev"] == "serverInfo" for e in evs), 5, "serverInfo")
                    break
                except AssertionError:
                    client.close()
                    client = None
                    time.sleep(0.5)
            assert client is not None, "no viewer to connect to"
            client.send(op="subscribe_all", count_only=True)
        time.sleep(WARMUP_S)
        c0 = cpu_seconds(pid) if pid else 0.0
        d0 = diags[-1] if diags else None
        if client is not None:
            client.send(op="stats")
            stats0 = client.wait_for(lambda evs: [e for e in evs if e["ev"] == "stats"], 10, "stats")[-1]
        w0 = time.monotonic()
        probe.measuring.set()
        time.sleep(window_s)
        probe.measuring.clear()
        wall = time.monotonic() - w0
        if view:
            assert pid is not None and d0 is not None
            out["cpu_percent"] = round(100 * (cpu_seconds(pid) - c0) / wall, 2)
            d1 = diags[-1]
            out["messages_per_s"] = round((d1.counters.get("forwarded", 0) - d0.counters.get("forwarded", 0))
                                          / (d1.uptime_s - d0.uptime_s), 1)
            out["dropped"] = d1.counters.get("dropped", 0) + d1.counters.get("client_backlog_full", 0)
            assert client is not None
            client.send(op="stats")
            stats1 = client.wait_for(lambda evs: [e for e in evs if e["ev"] == "stats"][1:], 10, "stats")[-1]
            got = sum(stats1["counts"].values()) - sum(stats0["counts"].values())
            out["client_messages_per_s"] = round(got / wall, 1)
            out["client_channels"] = len(stats1["counts"])
    finally:
        if client is not None:
            client.close()
        proc.terminate()
        proc.communicate(timeout=60)
        b.close()
        s.close()
    out.update(probe.figures())
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--window", type=float, default=20.0, help="seconds of 1x running to measure over")
    p.add_argument("--pairs", type=int, default=1, help="alternate without/with this many times (medians)")
    a = p.parse_args()
    runs: list[dict] = []
    for _ in range(a.pairs):
        runs.append({"view": False, **run(a.window, view=False)})
        runs.append({"view": True, **run(a.window, view=True)})
    w = [r for r in runs if r["view"]]
    wo = [r for r in runs if not r["view"]]

    def med(rs: list[dict], k: str) -> float:
        return round(statistics.median(r[k] for r in rs), 2)

    result = {"cpu_percent": med(w, "cpu_percent"), "messages_per_s": med(w, "messages_per_s"),
              "client_messages_per_s": med(w, "client_messages_per_s"),
              "client_channels": w[-1]["client_channels"], "dropped": sum(r["dropped"] for r in w),
              "latency_p99_us_with_viewer": med(w, "observer_latency_p99_us"),
              "latency_p99_us_without": med(wo, "observer_latency_p99_us"),
              "latency_p50_us_with_viewer": med(w, "observer_latency_p50_us"),
              "latency_p50_us_without": med(wo, "observer_latency_p50_us"),
              "load_average": round(os.getloadavg()[0], 1), "runs": runs}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
