"""Time from `hpr up` to its exit for each failure it must catch (tests/test_stack_fail_fast.py checks
the behaviour; this measures how fast). Each case runs ``--runs`` times; the median wall seconds are
reported. Input errors exit before any process starts; the runtime cases start a stack first.

    python benchmarks/fail_fast.py [--runs 3]

Last line of stdout: one JSON object, case → median seconds to exit (and the exit code seen).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

from services.collapse_detector.model import DEFAULT_MODEL

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pids(robot: str, service: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", f"common.cli run {service} --robot {robot} "], capture_output=True,
                         text=True).stdout
    return [int(x) for x in out.split()]


def up(tmp: Path, robot: str, *args: str, sim: bool = True) -> subprocess.Popen:
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONUNBUFFERED="1")
    argv = [sys.executable, "-m", "common.cli", "up", *(["--sim"] if sim else []), "--quiet", "--robot", robot,
            "--rendezvous", f"tcp/127.0.0.1:{free_port()}", *args]
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def one(case: str, tmp: Path, n: int) -> tuple[float, int]:
    robot = f"b{os.getpid()}x{n}"
    mission = str(ROOT / "tests" / "data" / "mission_short.json")
    (tmp / "colour.json").write_text('{"waypoints": [[0, 0], [5, 0]], "colour": "red"}')
    (tmp / "robot.json5").write_text("{}")
    (tmp / "robot.toml").write_text(f'[bus]\nzenoh_config = "{tmp}/robot.json5"\n\n[gps]\nport = "{tmp}/no-midg"\n')
    with zipfile.ZipFile(tmp / "broken.pt", "w") as z:  # passes the preflight; only torch can tell
        z.writestr("broken/data.pkl", b"not a pickle")
    shutil.copy(DEFAULT_MODEL.with_suffix(".json"), tmp / "broken.json")
    (tmp / "model.toml").write_text(f'[collapse_detector]\nmodel = "{tmp}/broken.pt"\n')
    args = {"missing mission": ["--mission", f"{tmp}/nope.json"], "unknown mission field": ["--mission",
            f"{tmp}/colour.json"], "bogus fault": ["--fault", "bogus:start=1"],
            "bad initial-soc": ["--initial-soc", "battery1=1.5"], "service config error": ["--config",
            f"{tmp}/model.toml"], "crash loop": ["--mission", mission, "--max-restarts", "1"],
            "SIGTERM": ["--mission", mission]}.get(case, [])
    t0 = time.monotonic()
    if case == "robot without hardware":
        proc = up(tmp, robot, "--config", str(tmp / "robot.toml"), sim=False)
    else:
        proc = up(tmp, robot, *args)
    start = t0
    if case == "crash loop":  # kill motion each time it appears; time from the last kill
        seen: set[int] = set()
        for _ in range(2):
            wait_for(lambda: bool(set(pids(robot, "motion")) - seen) or proc.poll() is not None, 120)
            for pid in set(pids(robot, "motion")) - seen:
                os.kill(pid, signal.SIGKILL)
                seen.add(pid)
        start = time.monotonic()
    elif case == "SIGTERM":  # time from the signal, once a service runs
        wait_for(lambda: bool(pids(robot, "motion")) or proc.poll() is not None, 120)
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=300)
    return time.monotonic() - start, proc.returncode


CASES = ["missing mission", "unknown mission field", "bogus fault", "bad initial-soc", "robot without hardware",
         "service config error", "crash loop", "SIGTERM"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per case (default: 3)")
    args = ap.parse_args()
    result: dict[str, dict[str, float | int]] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for case in CASES:
            times, codes = [], set()
            for n in range(args.runs):
                s, code = one(case, tmp, n)
                times.append(s)
                codes.add(code)
            result[case] = {"median_s": round(statistics.median(times), 2), "max_s": round(max(times), 2),
                            "exit_code": codes.pop() if len(codes) == 1 else -1}
            print(f"{case:24s} median {result[case]['median_s']:6.2f} s  max {result[case]['max_s']:6.2f} s  "
                  f"exit {result[case]['exit_code']}", file=sys.stderr)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
