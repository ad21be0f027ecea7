"""What one more piece of work per 100 Hz cycle costs a Python service on this machine.

``parsers.py``'s io floor is io_bridge's traffic in plain zenoh-python: one select and one read of the
port per SENSORS frame, two puts of ready-made payloads, one serial write per motor command. Here two
copies of it run at the same time, each in its own process against its own emulated board, with its
own Zenoh rendezvous and its own subscriber answering every wheel sample with a MotorCommand: one
plain, one doing one more step of io_bridge's own work per cycle (``parsers.FLOOR_STEPS``: the
command's encoding as text, its validation, formatting io/power, decoding the frames, the bridge).
Measured at once, both see the same machine, so their difference is the step's price after the
10 ms sleep between cycles, which on this VM is many times its price back to back (``wake.py``).

Prints one JSON object as the last line: per step, the CPU % of one core of the plain floor and of the
floor with the step in every pair, and the mean difference.

    python benchmarks/stage_cost.py [--pairs 2] [--window 15] [--steps validate_command,format_power]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import parsers  # noqa: E402
from benchmarks.wake import reference_loop_us  # noqa: E402
from common import bus  # noqa: E402


def one_side(step: str, window_s: float) -> float:
    """The floor (with ``step``) measured as parsers.py measures io_bridge, on a rendezvous of its own."""
    parsers.WINDOW_S = window_s
    rv = f"tcp/127.0.0.1:{parsers.free_port()}"
    session = bus.open_session(None, rv)
    try:
        return parsers.io_bridge_cpu(rv, session, floor=True, step=step)[0]
    finally:
        session.close()


def pair(step: str, window_s: float) -> tuple[float, float]:
    """(plain floor, floor with ``step``), measured at the same time in two processes."""
    procs = [subprocess.Popen([sys.executable, __file__, "--side", s, "--window", str(window_s)], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) for s in ("", step)]
    out = []
    for p in procs:
        stdout, _ = p.communicate(timeout=120 + window_s)
        if p.returncode != 0 or not stdout.strip():
            raise SystemExit(f"stage_cost: the side measuring {step or 'the floor'!r} failed (exit {p.returncode})")
        out.append(float(stdout.strip().splitlines()[-1]))
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=2, help="pairs measured per step")
    ap.add_argument("--window", type=float, default=15.0, help="measured seconds per side, after 2 s of warm-up")
    ap.add_argument("--steps", default=",".join(parsers.FLOOR_STEPS), help="comma-separated steps to price")
    ap.add_argument("--side", default=None, help=argparse.SUPPRESS)  # internal: measure one side, print its CPU %
    args = ap.parse_args()
    if args.side is not None:
        print(round(one_side(args.side, args.window), 3))
        return
    steps = [s for s in args.steps.split(",") if s]
    unknown = set(steps) - set(parsers.FLOOR_STEPS)
    if unknown:
        ap.error(f"unknown step(s) {', '.join(sorted(unknown))}; known: {', '.join(parsers.FLOOR_STEPS)}")
    result: dict[str, object] = {"reference_loop_us": reference_loop_us(), "window_s": args.window}
    for step in steps:
        pairs = [pair(step, args.window) for _ in range(args.pairs)]
        result[step] = {"floor_cpu_percent": [round(a, 2) for a, _ in pairs],
                        "with_step_cpu_percent": [round(b, 2) for _, b in pairs],
                        "mean_difference": round(sum(b - a for a, b in pairs) / len(pairs), 2)}
        print(f"{step}: {result[step]}", file=sys.stderr, flush=True)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
