"""Recorder benchmark: sustained messages/s with zero loss, and MB per hour of the default mission mix.

1. Throughput. For each offered rate (msg/s), a fresh recorder process (``hpr record``, default
   settings: fsync every 0.5 s, zstd, Foxglove channels) records while this process publishes
   "typical messages" — the simulator's per-step mix (sim/clock, io/power, io/wheels, motion/cmd,
   motion/state, GPS, power/state, collapse) from tests/recorder_mission.py, each with its own
   sequence — paced in 1 ms batches through ordinary Zenoh publishers (default congestion
   control). The recorder is then stopped and its FILE is read: ``lost`` = published − found in the
   file. ``msgs_per_s`` is the highest achieved rate with zero loss.
2. Size. The mission mix written through the recorder's writer with its real-time flush cadence
   (a chunk every 0.5 s of mission time), extrapolated to one hour at the full stack's
   ~1 000 msg/s (sizing target) → ``mb_per_hour``; ``mission_mb_per_hour`` is the same at the mix's own rate.

Run: python benchmarks/recorder.py [--seconds 3] [--rates 10000 20000 30000 40000]
Prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import bus, keys  # noqa: E402
from services.recorder.mcapfile import BusMcapWriter, iter_recording  # noqa: E402
from services.recorder.replay import publish_on_zenoh  # noqa: E402
from tests.recorder_mission import mission  # noqa: E402

STACK_MSGS_PER_S = 1000.0  # sizing target: the full stack on the robot produces about 1 000 msg/s


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def typical_messages(n_s: float = 20.0) -> list[tuple[str, bytes, str]]:
    out = []
    for key, msg in mission(duration_s=n_s, t0_ns=1_000_000_000):
        out.append((key, bus.encode(msg), "application/json;" + type(msg).__name__))
    return out


def throughput(rate: float, seconds: float, msgs: list[tuple[str, bytes, str]]) -> dict:
    rv = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "bench.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "common.cli", "record", str(out), "--rendezvous", rv,
                                 "--keys", "hpr/bench/**"], cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        s = bus.open_session(None, rv)
        try:
            if not bus.wait_for_liveliness(s, keys.health_token("r1", "recorder"), 30):
                raise RuntimeError("recorder did not start")
            publish, close = publish_on_zenoh(s, block=False)
            # rename to robot "bench", one key per topic as on the real bus
            items = [("hpr/bench/" + k.split("/", 2)[2], p, e) for k, p, e in msgs]
            for k, p, e in items[:50]:
                publish(k, p, e)  # declare the publishers
            time.sleep(0.7)
            warm = 50
            total = int(rate * seconds)
            sent = 0
            t0 = time.perf_counter()
            i = warm
            while sent < total:
                due = int((time.perf_counter() - t0) * rate) + 1
                while sent < min(due, total):
                    k, p, e = items[i % len(items)]
                    publish(k, p, e)
                    sent += 1
                    i += 1
                if sent < due:
                    continue
                time.sleep(0.0005)
            elapsed = time.perf_counter() - t0
            time.sleep(1.0)
            close()
        finally:
            s.close()
            proc.terminate()
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        found = sum(1 for _s, c, _m in iter_recording(out) if c.topic.startswith("hpr/bench/")
                    and not c.metadata.get("derived"))
        size = out.stat().st_size
    sent_total = sent + warm
    return {"offered": rate, "achieved": sent / elapsed, "sent": sent_total, "found": found,
            "lost": sent_total - found, "file_mb": size / 1e6}


def size_per_hour(msgs_s: float = 60.0) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "size.mcap"
        w = BusMcapWriter(path, fsync=False)
        base = time.time_ns()
        n = 0
        last_flush = 0
        for key, msg in mission(duration_s=msgs_s, t0_ns=1_000_000_000):
            w.write(key, bus.encode(msg), "application/json;" + type(msg).__name__, base + msg.stamp)
            n += 1
            if msg.stamp - last_flush >= 500_000_000:  # the recorder's 0.5 s flush cadence
                w.flush()
                last_flush = msg.stamp
        w.close()
        size = path.stat().st_size
    per_msg = size / n
    rate = n / msgs_s
    return per_msg * STACK_MSGS_PER_S * 3600 / 1e6, per_msg * rate * 3600 / 1e6, rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[10000, 20000, 30000, 40000, 50000, 60000])
    a = ap.parse_args()
    msgs = typical_messages()
    levels = []
    best = 0.0
    lost_at_best = 0
    for rate in a.rates:
        r = throughput(rate, a.seconds, msgs)
        levels.append(r)
        print(json.dumps(r), flush=True)
        if r["lost"] == 0:
            best = max(best, r["achieved"])
        else:
            break
    mb_h, mission_mb_h, mission_rate = size_per_hour()
    first_loss = next((r for r in levels if r["lost"]), None)
    print(json.dumps({"msgs_per_s": round(best), "lost": lost_at_best,
                      "lost_at_next_rate": first_loss["lost"] if first_loss else 0,
                      "next_rate_achieved": round(first_loss["achieved"]) if first_loss else None,
                      "mb_per_hour": round(mb_h, 1), "mission_msgs_per_s": round(mission_rate),
                      "mission_mb_per_hour": round(mission_mb_h, 1), "seconds_per_level": a.seconds}))


if __name__ == "__main__":
    main()
