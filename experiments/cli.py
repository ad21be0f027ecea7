"""``hpr experiment controllers | kf | lifetime`` (import-light: the experiments load in the handlers)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cmd_controllers(args: argparse.Namespace) -> int:
    from experiments import motion
    from experiments.report import summary_text

    res = motion.controllers(args.out)
    print(json.dumps(res) if args.json else summary_text(res))
    return 0


def cmd_kf(args: argparse.Namespace) -> int:
    from experiments import motion
    from experiments.report import summary_text

    res = motion.kf(args.out, noise_rad_s=args.noise, seed=args.seed, mission_file=args.mission)
    print(json.dumps(res) if args.json else summary_text(res))
    return 0


def parse_socs(items: list[str]) -> dict[str, float]:
    """``PACK=SOC`` items → {pack: soc}; a bad item is an argparse error naming it."""
    socs = {}
    for item in items:
        pack, sep, value = item.partition("=")
        try:
            soc = float(value)
        except ValueError:
            soc = float("nan")
        if not sep or pack not in ("battery1", "battery2") or not 0.0 <= soc <= 1.0:
            raise argparse.ArgumentTypeError(f"--initial-soc {item!r}: expected battery1=SOC or battery2=SOC, "
                                             "SOC in [0, 1]")
        socs[pack] = soc
    return socs


def cmd_lifetime(args: argparse.Namespace) -> int:
    from experiments.lifetime import experiment

    try:
        socs = parse_socs(args.initial_soc)
    except argparse.ArgumentTypeError as exc:
        print(f"hpr experiment lifetime: error: {exc}", file=sys.stderr)
        return 2

    def progress(t: float) -> None:
        if not args.json:
            print(f"  … {t / 60:6.1f} min simulated", file=sys.stderr, flush=True)

    result = experiment(args.duration, full=not args.no_full, max_hours=args.max_hours, initial_soc=socs or None,
                        out=Path(args.out), progress=progress)
    if args.json:
        print(json.dumps(result))
    else:
        print((Path(args.out) / "lifetime.md").read_text())
    return 0


def register(registry) -> None:
    p = registry.experiment("controllers", "GPC vs PI (Cohen-Coon) vs PID (Ziegler-Nichols): step and NEDC "
                            "(thesis Fig. 23-42)", cmd_controllers)
    p.add_argument("--out", default="out/controllers", help="output folder (Markdown, CSV, PNG)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = registry.experiment("kf", "default mission with and without the wheel Kalman filter under encoder noise "
                            "(thesis Fig. 49-50)", cmd_kf)
    p.add_argument("--out", default="out/kf", help="output folder (Markdown, CSV, PNG)")
    p.add_argument("--noise", type=float, default=1.0, help="encoder speed noise σ, rad/s (default 1.0)")
    p.add_argument("--seed", type=int, default=1, help="sensor-noise seed (runs are repeatable)")
    p.add_argument("--mission", help="mission JSON (default: the package's default mission)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = registry.experiment("lifetime", "battery lifetime per source configuration (Table 10) and the backup's hours",
                            cmd_lifetime)
    p.add_argument("--duration", type=float, default=1200.0, help="simulated driving per configuration [s]")
    p.add_argument("--no-full", action="store_true", help="skip the full discharge with switch-over")
    p.add_argument("--max-hours", type=float, default=12.0, help="cap of the full discharge [h]")
    p.add_argument("--initial-soc", action="append", default=[], metavar="PACK=SOC",
                   help="start the full discharge from this SOC (e.g. battery1=0.3 for a quick run)")
    p.add_argument("--out", default="out/lifetime", help="output folder (Markdown, CSV, PNG, JSON)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
