"""``hpr power …``: talk to a running power_manager through its queryable (import-light).

    hpr power status [--json]
    hpr power set-sources battery+fc
    hpr power reset-soc battery1 --soc 1.0      (pack swapped or charged)

Each opens a plain session with :mod:`common.bus`, sends one query to
``hpr/<robot>/power_manager/cmd``, prints the reply and exits (0 ok, 1 refused, 2 no answer).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", help="robot TOML (for the robot id and rendezvous)")
    p.add_argument("--robot", help="robot id (default from the config, else r1)")
    p.add_argument("--rendezvous", help="rendezvous endpoint (default from the config / $HPR_RENDEZVOUS)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the answer (default 3)")
    p.add_argument("--json", action="store_true", help="print the raw JSON reply")


def query(args: argparse.Namespace, request: dict[str, Any]) -> tuple[int, dict[str, Any] | None]:
    from common import bus, keys
    from common.cli import robot_config_from_args

    cfg = robot_config_from_args(args)
    prog = f"hpr power {getattr(args, 'power_command', None) or ''}".rstrip()
    key = keys.query_key(cfg.robot.id, "power_manager", "cmd")
    # the operator's identity: [bus] zenoh_config of the robot TOML, else $ZENOH_CONFIG (docs/security.md)
    try:
        session = bus.open_session(cfg.bus.zenoh_config, cfg.bus.rendezvous)
    except (FileNotFoundError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2, None
    try:
        # the service declares its queryable before its liveliness token: once the token is seen, the
        # query is routed to it (a query sent before the routes settle would find nobody)
        if not bus.wait_for_liveliness(session, keys.health_token(cfg.robot.id, "power_manager"), args.timeout):
            print(f"{prog}: error: power_manager of robot {cfg.robot.id} is not running "
                  f"(no {keys.health_token(cfg.robot.id, 'power_manager')} within {args.timeout:g} s)", file=sys.stderr)
            return 2, None
        replies = session.get(key, payload=json.dumps(request).encode(), timeout=args.timeout)
        for reply in replies:
            if reply.ok is not None:
                return 0, json.loads(reply.ok.payload.to_bytes())
            print(f"{prog}: error reply: {reply.err.payload.to_bytes().decode(errors='replace')}", file=sys.stderr)
            return 1, None
    finally:
        session.close()
    print(f"{prog}: error: no power_manager answered on {key} within {args.timeout:g} s", file=sys.stderr)
    return 2, None


def _finish(args: argparse.Namespace, rc: int, reply: dict[str, Any] | None, show) -> int:
    if reply is None:
        return rc
    if args.json:
        print(json.dumps(reply, indent=2))
    elif reply.get("ok"):
        show(reply)
    if not reply.get("ok"):
        if not args.json:
            print(f"hpr power {getattr(args, 'power_command', None) or ''}: refused: {reply.get('error')}".replace(
                " :", ":"), file=sys.stderr)
        return 1
    return 0


def _show_status(reply: dict[str, Any]) -> None:
    st, s = reply["state"], reply["status"]
    from common.formatting import lifetime

    print(f"configuration {st['configuration']}  active {st['active_pack']}  bus {st['bus_v']:.2f} V  "
          f"phase {s['phase']}  lifetime {lifetime(st.get('lifetime_h'))}  "
          f"H2 {st['hydrogen_used_g']:.2f} g")
    print(f"{'source':<10} {'present':<8} {'relay':<6} {'V':>7} {'A':>7} {'SOC':>7} {'Ah':>8} {'Wh out':>8} "
          f"{'Wh in':>7}  health")
    for name in ("battery1", "battery2", "supercap", "fuel_cell"):
        x = st[name]
        soc = "—" if x["soc"] is None else f"{x['soc'] * 100:.2f}%"
        print(f"{name:<10} {('yes' if x['present'] else 'no'):<8} {('on' if x['connected'] else 'off'):<6} "
              f"{x['voltage']:7.2f} {x['current']:7.2f} {soc:>7} {x['charge_ah']:8.3f} {x['energy_wh']:8.2f} "
              f"{x['energy_in_wh']:7.2f}  {x['health']}")
    print(f"state file {reply['state_file']}")


def cmd_status(args: argparse.Namespace) -> int:
    rc, reply = query(args, {"op": "status"})
    return _finish(args, rc, reply, _show_status)


def cmd_set_sources(args: argparse.Namespace) -> int:
    rc, reply = query(args, {"op": "set-sources", "configuration": args.configuration})
    return _finish(args, rc, reply, lambda r: print(
        f"configuration {r['configuration']} on {r['active_pack']}: "
        + " ".join(f"{k}={'on' if v else 'off'}" for k, v in r["target"].items()) + f" (phase {r['phase']})"))


def cmd_reset_soc(args: argparse.Namespace) -> int:
    rc, reply = query(args, {"op": "reset-soc", "pack": args.pack, "soc": args.soc})
    return _finish(args, rc, reply, lambda r: print(f"{r['pack']}: SOC set to {r['soc']:.4f}"))


def register(registry) -> None:
    p = registry.subcommand("power", "status", "show the power manager's sources, SOC and lifetime", cmd_status)
    _common(p)
    p = registry.subcommand("power", "set-sources", "switch the source configuration (make-before-break)",
                            cmd_set_sources)
    p.add_argument("configuration", help="battery, battery+sc, battery+fc or battery+sc+fc")
    _common(p)
    p = registry.subcommand("power", "reset-soc", "set a pack's SOC after a swap or a full charge", cmd_reset_soc)
    p.add_argument("pack", choices=["battery1", "battery2"], help="the pack recharged or swapped")
    p.add_argument("--soc", type=float, default=1.0, help="new state of charge in [0, 1] (default 1.0)")
    _common(p)
