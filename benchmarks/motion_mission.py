"""A huge mission arriving on the bus while motion drives: its memory and the gaps in motion/cmd.

A ``hpr run motion`` process is fed wheel samples at 100 Hz and GPS fixes at 10 Hz over loopback
Zenoh (as the simulator would); after ``--settle`` seconds one MissionPath of N waypoints × L laps
(a circle of 0.5 m segments) is published on motion/mission and the run goes on for ``--seconds``.
Per case: ``rss_before_mb`` (VmRSS before the mission), ``rss_peak_mb`` (VmHWM at the end),
``max_gap_ms`` / ``p999_gap_ms`` between consecutive motion/cmd arrivals after the mission was
sent (the 100 Hz period is 10 ms), ``answered`` = commands / wheel samples after the mission, and
the motion diagnostics ``missions`` (adopted) and ``missions_rejected`` counters.

Run: python benchmarks/motion_mission.py [--cases 100000x1 100000x30] [--seconds 8]
Prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import bus, keys  # noqa: E402
from common import messages as m  # noqa: E402

ROBOT = "benchmission"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def status_mb(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def circle_mission(n: int, laps: int) -> m.MissionPath:
    """n waypoints on a closed circle (so laps chain end to start), 0.5 m apart up to a 3 km radius."""
    radius = min(0.5 * n / (2 * math.pi), 3000.0)
    pts = [m.Waypoint(e_m=radius * math.sin(2 * math.pi * k / (n - 1)),
                      n_m=radius * (1 - math.cos(2 * math.pi * k / (n - 1)))) for k in range(n)]
    return m.MissionPath(stamp=0, seq=0, name=f"bench-{n}x{laps}", waypoints=pts, speed_m_s=0.6, laps=laps)


def run_case(n: int, laps: int, settle_s: float, seconds: float) -> dict:
    rendezvous = f"tcp/127.0.0.1:{free_port()}"
    session = bus.open_session(None, rendezvous)
    proc = subprocess.Popen([sys.executable, "-m", "common.cli", "run", "motion", "--rendezvous", rendezvous,
                             "--robot", ROBOT], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    b = bus.Bus(session, ROBOT)
    arrivals: list[float] = []
    diags: dict[str, float] = {}
    lock = threading.Lock()

    def on_cmd(_msg, _key):
        with lock:
            arrivals.append(time.monotonic())

    b.subscribe(keys.MOTOR_CMD, on_cmd)
    b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.update(msg.counters), service="motion")
    try:
        if not bus.wait_for_liveliness(session, keys.health_token(ROBOT, "motion"), 60):
            raise RuntimeError("motion never came up")
        wheels, enu, mission_pub = b.publisher(keys.WHEELS), b.publisher(keys.GPS_ENU), b.publisher(keys.MISSION)
        msg = circle_mission(n, laps)
        sent = {"after": 0, "t_mission": math.inf}
        step = 0
        t0 = time.monotonic()
        rss_before = math.nan
        next_t = t0
        while time.monotonic() - t0 < settle_s + seconds:
            now = time.monotonic()
            if math.isinf(sent["t_mission"]) and now - t0 >= settle_s:
                rss_before = status_mb(proc.pid, "VmRSS")
                sent["t_mission"] = time.monotonic()
                threading.Thread(target=mission_pub.put, args=(msg,), daemon=True).start()
            if step % 10 == 0:
                enu.put(m.EnuPosition(stamp=0, seq=0, e_m=0.0, n_m=0.0, u_m=0.0, valid=True, origin_lat_deg=25.31,
                                      origin_lon_deg=55.49, origin_alt_m=0.0))
            wheels.put(m.WheelSpeeds(stamp=0, seq=0, left_rad_s=0.0, right_rad_s=0.0, left_counts=0,
                                     right_counts=0, dt_s=0.01, step=step))
            if now >= sent["t_mission"]:
                sent["after"] += 1
            step += 1
            next_t += 0.01
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(1.5)  # the last diagnostics (1 Hz)
        rss_peak = status_mb(proc.pid, "VmHWM")
        alive = proc.poll() is None
        with lock:
            after = [t for t in arrivals if t >= sent["t_mission"]]
        gaps = sorted((b_ - a) * 1000.0 for a, b_ in zip(after, after[1:], strict=False))
        return {"case": f"{n}x{laps}", "rss_before_mb": round(rss_before, 1), "rss_peak_mb": round(rss_peak, 1),
                "max_gap_ms": round(gaps[-1], 1) if gaps else None,
                "p999_gap_ms": round(gaps[int(0.999 * (len(gaps) - 1))], 1) if gaps else None,
                "answered": round(len(after) / max(1, sent["after"]), 3), "alive": alive,
                "missions": diags.get("missions", 0), "missions_rejected": diags.get("missions_rejected", 0)}
    finally:
        b.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        session.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["100000x1", "100000x30", "20000x1", "20000x10"], metavar="NxLAPS")
    ap.add_argument("--settle", type=float, default=3.0)
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()
    results = []
    for case in args.cases:
        n, laps = (int(x) for x in case.split("x"))
        results.append(run_case(n, laps, args.settle, args.seconds))
        print(json.dumps(results[-1]), flush=True)
    print(json.dumps({"cases": results}))


if __name__ == "__main__":
    main()
