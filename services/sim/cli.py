"""`hpr sim …` subcommands (import-light: models are imported inside the handlers)."""

from __future__ import annotations

import argparse
import json
import sys

from models.robot import CONTROL_PERIOD_S


def cmd_discharge(args: argparse.Namespace) -> int:
    from common.traces import TraceWriter
    from services.sim.discharge import discharge
    from services.sim.loads import LoadError, parse_load

    try:
        profile = parse_load(args.load)
        if not (0.0 <= args.soc <= 1.0):
            raise LoadError(f"--soc {args.soc}: must be in [0, 1]")
        if not (0.0 < args.dt <= 1.0):
            raise LoadError(f"--dt {args.dt}: must be in (0, 1] s")
        period = args.dt if args.csv_period is None else args.csv_period
        if not (0.0 < period <= 3600.0):
            raise LoadError(f"--csv-period {period:g}: must be in (0, 3600] s")
        every = round(period / args.dt)
        if every < 1 or abs(every * args.dt - period) > 1e-9 * period:
            raise LoadError(f"--csv-period {period:g}: must be a whole multiple of --dt {args.dt:g} s")
    except LoadError as exc:
        print(f"hpr sim discharge: error: {exc}", file=sys.stderr)
        return 2
    writer = None
    if args.csv:
        try:
            writer = TraceWriter(args.csv, period, extra=("soc",))
        except OSError as exc:
            print(f"hpr sim discharge: error: {args.csv}: {exc.strerror}", file=sys.stderr)
            return 2
    try:
        res = discharge(profile, args.sources, dt=args.dt, soc0=args.soc, max_hours=args.max_hours,
                        trace_period_s=period if writer else None, on_sample=writer.add if writer else None)
        if writer is not None:
            writer.close()
    except OSError as exc:  # the trace file (disk full, …)
        print(f"hpr sim discharge: error: {args.csv}: {exc.strerror}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res.summary()))
    else:
        h = res.runtime_s / 3600.0
        print(f"load {args.load} from {args.sources}: runtime {res.runtime_s:.1f} s ({h:.3f} h), "
              f"energy {res.energy_wh:.2f} Wh, end voltage {res.end_voltage_v:.3f} V, "
              f"pack {res.pack_ah:.3f} Ah" + ("" if res.reached_cutoff else " (cutoff not reached)"))
    return 0


def register(registry) -> None:
    p = registry.subcommand("sim", "discharge", "discharge a pack (or the configured sources) to cutoff",
                            cmd_discharge)
    p.add_argument("--load", required=True,
                   help="constant:A | square:A,F | sine:A,F | triangle:A,F (mean A, F Hz, optional swing) | csv:FILE")
    p.add_argument("--sources", default="battery", choices=["battery", "battery+sc", "battery+fc", "battery+sc+fc"],
                   help="source configuration (thesis Table 10)")
    p.add_argument("--soc", type=float, default=1.0, help="initial SOC (default 1)")
    p.add_argument("--dt", type=float, default=CONTROL_PERIOD_S, help=f"step Δ [s] (default {CONTROL_PERIOD_S})")
    p.add_argument("--max-hours", type=float, default=200.0, help="give up after this long")
    p.add_argument("--json", action="store_true", help="print one JSON object: runtime_s, energy_wh, end_voltage_v")
    p.add_argument("--csv", metavar="OUT", help="write the pack trace t,voltage,current,soc (s, V, A discharging "
                   "positive, true SOC): what `hpr collapse detect` reads; OUT ending in .gz is gzip-compressed")
    p.add_argument("--csv-period", type=float, metavar="S",
                   help="trace sample period [s], a multiple of --dt (default: every step, --dt; the collapse "
                   f"detector needs {CONTROL_PERIOD_S} s)")
