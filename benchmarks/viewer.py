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

``--flood``: the second run of each pair is the viewer under attack instead — ``hpr up --sim --view
--operate`` and 30 real Foxglove clients (tests/foxglove_client/flood.js) subscribed to 40 channels each,
firing 200 service calls of 1 MiB at once every 2 s — against the stack without a viewer. The figures
are the simulator's own: missed lockstep answers per second (``misses``) and the plant's answer
latency (``answer_latency_p50_us``/``_p99_us``, io/wheels out to motion/cmd in, over its last 1000
steps), plus what the viewer did with the calls (``calls_refused``). ``--floor`` adds a third run per round: no
viewer, the same call bytes sent by as many connections into a WebSocket sink that drops them
(tests/foxglove_client/sink.js) — the cost of moving them on this host at all. The flood's Node process runs under
SCHED_IDLE like the viewer: what it measures is the viewer's work, not a co-located CPU hog's (which any
process on the host can be, with or without a viewer).

    python benchmarks/viewer.py [--window 20] [--pairs 1] [--flood]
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
# The flood as first reported: 30 clients × 40 subscriptions, 200 concurrent 1 MiB status calls (every 2 s here)
FLOOD = {"clients": 30, "subscriptions": 40, "calls": 200, "call_bytes": 1 << 20, "period_ms": 2000}


def sim_diag(diags: list[m.Diagnostics]) -> m.Diagnostics | None:
    return next((d for d in reversed(diags) if d.service == "sim"), None)


def idle() -> None:
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def flood_run(window_s: float, flood: bool, floor: bool = False) -> dict:
    """One run at 1x: without a viewer, or with one under the flood; the simulator's misses and latency.
    ``floor``: no viewer, but the flood's call bytes sent to a WebSocket sink that drops them
    (tests/foxglove_client/sink.js): what moving those bytes on this host costs the loop by itself."""
    import subprocess

    rendezvous = free_rendezvous()
    robot = f"bf{os.getpid()}{int(flood)}"
    port = free_port()
    proc = up(rendezvous, robot, "--speed", "1.0", "--duration", str(window_s + 60),
              *(["--view", str(port), "--operate"] if flood else []))
    s = bus.open_session(None, rendezvous)
    b = bus.Bus(s, robot)
    diags: list[m.Diagnostics] = []
    for name in ("sim", "viewer"):
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service=name)
    attacker = None
    out: dict = {}
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and sim_diag(diags) is None:
            time.sleep(0.2)
        if floor:
            from tests.foxglove_ws import ensure_client

            attacker = subprocess.Popen(
                ["node", str(ensure_client().parent / "sink.js"), str(port), str(FLOOD["clients"]),
                 str(FLOOD["calls"]), str(FLOOD["call_bytes"]), str(FLOOD["period_ms"])],
                stdout=subprocess.PIPE, text=True, preexec_fn=idle)
            assert attacker.stdout is not None
            while time.monotonic() < deadline and json.loads(attacker.stdout.readline())["frames"] == 0:
                pass
        if flood:
            from tests.foxglove_ws import ensure_client

            client_dir = ensure_client().parent
            attacker = subprocess.Popen(
                ["node", str(client_dir / "flood.js"), f"ws://127.0.0.1:{port}", str(FLOOD["clients"]),
                 str(FLOOD["subscriptions"]), str(FLOOD["calls"]), str(FLOOD["call_bytes"]),
                 f"hpr/{robot}/power_manager/status", str(FLOOD["period_ms"])],
                stdout=subprocess.PIPE, text=True, preexec_fn=idle)
            assert attacker.stdout is not None
            while time.monotonic() < deadline:
                st = json.loads(attacker.stdout.readline())
                if st["clients"] == FLOOD["clients"] and (st["calls_sent"] > 0 or not FLOOD["calls"]):
                    break
        time.sleep(WARMUP_S)
        d0 = sim_diag(diags)
        w0 = time.monotonic()
        time.sleep(window_s)
        d1 = sim_diag(diags)
        assert d0 is not None and d1 is not None
        wall = d1.uptime_s - d0.uptime_s
        out["misses_per_s"] = round((d1.counters.get("misses", 0) - d0.counters.get("misses", 0)) / wall, 2)
        out["steps_per_s"] = round((d1.counters.get("steps", 0) - d0.counters.get("steps", 0)) / wall, 1)
        out["answer_latency_p50_us"] = d1.counters.get("answer_latency_p50_us", 0)
        out["answer_latency_p99_us"] = d1.counters.get("answer_latency_p99_us", 0)
        out["window_s"] = round(time.monotonic() - w0, 1)
        if flood:
            v = next((d for d in reversed(diags) if d.service == "viewer"), None)
            out["viewer_calls"] = v.counters.get("calls", 0) if v else None
            out["viewer_calls_refused"] = v.counters.get("calls_refused", 0) if v else None
            out["viewer_clients"] = v.counters.get("clients", 0) if v else None
            out["viewer_thin_stride"] = v.counters.get("thin_stride", 1) if v else None
    finally:
        if attacker is not None:
            attacker.kill()
            attacker.communicate()
        proc.terminate()
        proc.communicate(timeout=60)
        b.close()
        s.close()
    return out


def flood_main(window_s: float, pairs: int, floor: bool) -> None:
    runs: list[dict] = []
    for _ in range(pairs):
        runs.append({"flood": False, **flood_run(window_s, False)})
        runs.append({"flood": True, **flood_run(window_s, True)})
        if floor:
            runs.append({"flood": False, "floor": True, **flood_run(window_s, False, floor=True)})
    fl = [r for r in runs if r["flood"]]
    base = [r for r in runs if not r["flood"] and not r.get("floor")]
    bytes_only = [r for r in runs if r.get("floor")]

    def med(rs: list[dict], k: str) -> float:
        return round(statistics.median(r[k] for r in rs), 2)

    groups = (("_without_viewer", base), ("_flooded", fl), *((("_bytes_only", bytes_only),) if floor else ()))
    result = {k + suffix: med(rs, k) for k in ("misses_per_s", "answer_latency_p50_us", "answer_latency_p99_us")
              for suffix, rs in groups}
    result.update({"flood": FLOOD, "load_average": round(os.getloadavg()[0], 1), "runs": runs})
    print(json.dumps(result))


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
    p.add_argument("--flood", action="store_true", help="the viewer under 30 clients' flood against no viewer")
    p.add_argument("--floor", action="store_true", help="with --flood: also the flood's call bytes into a sink")
    for k, v in FLOOD.items():
        p.add_argument(f"--flood-{k.replace('_', '-')}", type=int, default=v, help=f"with --flood ({k})")
    a = p.parse_args()
    FLOOD.update({k: getattr(a, f"flood_{k}") for k in FLOOD})
    if a.flood:
        flood_main(a.window, a.pairs, a.floor)
        return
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
