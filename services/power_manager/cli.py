"""``hpr power …``: talk to a running power_manager through its queryable (import-light).

    hpr power status [--json]
    hpr power set-sources battery+fc
    hpr power reset-soc battery1 --soc 1.0      (pack swapped or charged)

Each opens a session with :mod:`common.bus` as the operator (the robot's config, or the `hpr up --sim`
run of this robot found by common/discovery.py), sends one query to ``hpr/<robot>/power_manager/cmd``,
prints the reply and exits (0 ok, 1 refused, 2 no answer, saying what it looked for and where).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", help="robot TOML (for the robot id and rendezvous)")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config with the operator's credentials (default: "
                   "$ZENOH_CONFIG, [bus] zenoh_config, else the `hpr up --sim` run of this robot, docs/security.md)")
    p.add_argument("--robot", help="robot id (default from the config, else r1)")
    p.add_argument("--rendezvous", help="rendezvous endpoint (default from the config / $HPR_RENDEZVOUS)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the answer (default 3)")
    p.add_argument("--json", action="store_true", help="print the raw JSON reply")


# How long a tool looks for the power manager's health token before saying it sees none: a live stack's
# token reaches a new session within 20–300 ms on 2 busy cores (services/stack/up.py STACK_CHECK_S).
SEE_TIMEOUT_S = 0.8


def query(args: argparse.Namespace, request: dict[str, Any]) -> tuple[int, dict[str, Any] | None]:
    from common import bus, keys
    from common.cli import resolve_bus
    from common.discovery import elsewhere

    # the operator's identity: --config's [bus] zenoh_config, $ZENOH_CONFIG, or the `hpr up --sim` run's
    where = resolve_bus(args)
    cfg = where.config
    prog = f"hpr power {getattr(args, 'power_command', None) or ''}".rstrip()
    robot, rendezvous = cfg.robot.id, cfg.bus.rendezvous
    key = keys.query_key(robot, "power_manager", "cmd")
    try:
        session = bus.open_session(where.zenoh_config, rendezvous, wait_for_peers=False)
    except (FileNotFoundError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2, None
    try:
        # the service declares its queryable before its liveliness token: once the token is seen, the
        # query is routed to it (a query sent before the routes settle would find nobody)
        token = keys.health_token(robot, "power_manager")
        if not bus.wait_for_liveliness(session, token, min(args.timeout, SEE_TIMEOUT_S)):
            print(f"{prog}: error: no power_manager of robot {robot} seen at {rendezvous} within "
                  f"{min(args.timeout, SEE_TIMEOUT_S):g} s (looked for {token}; {where.describe()})"
                  f"{elsewhere(robot, rendezvous)}", file=sys.stderr)
            return 2, None
        replies = session.get(key, payload=json.dumps(request).encode(), timeout=args.timeout)
        for reply in replies:
            if reply.ok is not None:
                return 0, json.loads(reply.ok.payload.to_bytes())
            print(f"{prog}: error reply: {reply.err.payload.to_bytes().decode(errors='replace')}", file=sys.stderr)
            return 1, None
    finally:
        session.close()
    why = ("; it is live, so this session is likely not the operator and access control dropped the query "
           "(give the robot's config: -c robot.toml, --zenoh-config or ZENOH_CONFIG, docs/security.md)"
           if where.zenoh_config is None else "")
    print(f"{prog}: error: power_manager of robot {robot} is live at {rendezvous} but did not answer {key} "
          f"within {args.timeout:g} s ({where.describe()}){why}", file=sys.stderr)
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
