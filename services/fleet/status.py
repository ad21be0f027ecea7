"""`hpr fleet status` once inside the ground's namespace: imports only what it needs (no command tree), so a
table asked every second costs one light interpreter start (``python -m services.fleet.status``)."""

from __future__ import annotations

import argparse
import json
import sys
import time

from common import fleet


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hpr fleet status")
    ap.add_argument("--fleet-dir", required=True)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--timeout", type=float, default=5.0)
    a = ap.parse_args(argv)
    from services.fleet import ground, sim

    try:
        p = sim.load(a.fleet_dir)
    except ValueError as exc:
        print(f"hpr fleet status: error: {exc}", file=sys.stderr)
        return 2
    while True:
        try:
            body = ground.query_status(p.ground_client, a.timeout)
        except ValueError as exc:
            print(f"hpr fleet status: error: {exc}", file=sys.stderr)
            return 2
        if a.json:
            print(json.dumps(body))
            return 0
        out = fleet.format_table(body["robots"])
        print(("\033[H\033[J" + out) if sys.stdout.isatty() else out + "\n", flush=True)
        time.sleep(1.0)


if __name__ == "__main__":
    sys.exit(main())
