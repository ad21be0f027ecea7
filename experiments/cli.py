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


class LifetimeProgress:
    """One status line on stderr per running part: a bar for each configuration's fixed drive, hours and
    SOC for the full discharge (which ends when the packs are spent). Redrawn in place on a terminal;
    otherwise a line when a part starts and every tenth of its run."""

    WIDTH = 20

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.state: dict[str, str] = {}
        self._last_decile: dict[str, int] = {}

    def __call__(self, label: str, t_s: float, total_s: float, soc: float) -> None:
        frac = min(1.0, t_s / total_s) if total_s > 0 else 0.0
        if label == "full discharge":
            text = f"{label}: {t_s / 3600:5.2f} h simulated, battery1 SOC {soc:5.3f}"
        else:
            n = int(frac * self.WIDTH)
            text = f"{label:13s} [{'#' * n}{'.' * (self.WIDTH - n)}] {100 * frac:3.0f} %"
        self.state[label] = text
        if self.tty:
            self.stream.write("\r" + " | ".join(self.state.values())[:200] + "\033[K")
            self.stream.flush()
            return
        decile = int(frac * 10)
        if self._last_decile.get(label) != decile:
            self._last_decile[label] = decile
            print("  " + text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty and self.state:
            self.stream.write("\n")
            self.stream.flush()


def cmd_lifetime(args: argparse.Namespace) -> int:
    from experiments.lifetime import experiment, summary

    try:
        socs = parse_socs(args.initial_soc)
    except argparse.ArgumentTypeError as exc:
        print(f"hpr experiment lifetime: error: {exc}", file=sys.stderr)
        return 2
    if not -5.0 <= args.battery_current_offset <= 5.0:
        print(f"hpr experiment lifetime: error: --battery-current-offset {args.battery_current_offset:g}: "
              "expected amperes in [-5, 5]", file=sys.stderr)
        return 2
    if args.load_scale is not None and not 0.0 < args.load_scale <= 5.0:
        print(f"hpr experiment lifetime: error: --load-scale {args.load_scale:g}: expected a factor in (0, 5]",
              file=sys.stderr)
        return 2
    if args.fc_current_limit is not None and not 0.5 <= args.fc_current_limit <= 14.0:
        print(f"hpr experiment lifetime: error: --fc-current-limit {args.fc_current_limit:g}: expected amperes in "
              "[0.5, 14]", file=sys.stderr)
        return 2
    bar = None if args.json else LifetimeProgress()
    try:
        result = experiment(args.duration, full=not args.no_full, max_hours=args.max_hours, initial_soc=socs or None,
                            out=Path(args.out), progress=bar, battery_current_offset_a=args.battery_current_offset,
                            load_scale=args.load_scale, jobs=args.jobs, fc_current_limit_a=args.fc_current_limit)
    finally:
        if bar is not None:
            bar.close()
    print(json.dumps(result) if args.json else summary(result))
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
    p.add_argument("--battery-current-offset", type=float, default=0.0, metavar="A",
                   help="true offset of battery 1's current sensor, the one feeding the Coulomb counter "
                        "(amperes, default 0; the LEM datasheet allows ±0.4 A on a 20 A channel)")
    p.add_argument("--load-scale", type=float, default=None, metavar="F",
                   help="scale of the calibrated mission load (rolling resistance, turn scrub, electronics); "
                        "default 1, or 0.65 with an offset (docs/sim.md, the thesis's fuel-cell rows)")
    p.add_argument("--fc-current-limit", type=float, default=None, metavar="A",
                   help="cap the stack current, as a flow-limited hydrogen supply would (amperes; default: the "
                        "curve's end, 14 A); 2.0 explains Table 10's fuel-cell rows (docs/sim.md)")
    p.add_argument("--jobs", type=int, default=2, choices=[1, 2],
                   help="2 (default): the full discharge in a second process beside the configurations")
    p.add_argument("--out", default="out/lifetime", help="output folder (Markdown, CSV, PNG, JSON)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
