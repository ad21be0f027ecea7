"""power_manager service: source configurations, SOC per pack, lifetime, make-before-break switch-over.

Reads:   io/power (PowerSample, 100 Hz), io/relays (RelayState), collapse/<pack> (CollapseAlarm)
Writes:  power/state (PowerState, 10 Hz on the service clock), power/relay_cmd (RelayCommand on
         change and re-sent every ``relay_resend_s``), power/events (Event: every relay command and
         change with its reason, alarms, rollbacks, restores)
Serves:  hpr/<robot>/power_manager/cmd (queryable, JSON): {"op": "status"},
         {"op": "set-sources", "configuration": "battery+fc"}, {"op": "reset-soc", "pack": "battery1", "soc": 1.0}
State:   <state_dir>/power_manager.json (atomic; restored on start; a corrupt file is set aside)
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from common import keys
from common.config import parse_initial_soc, validate_section
from common.messages import PACKS, CollapseAlarm, PowerSample, RelayCommand, RelayState
from common.runner import Request, ServiceContext, ServiceDef, ServiceError
from services.power_manager import commands
from services.power_manager.config import PowerManagerConfig
from services.power_manager.manager import PowerManager
from services.power_manager.state_store import StateStore, default_state_dir
from services.power_manager.switchover import Action, Command, Note

NAME = "power_manager"


def main(ctx: ServiceContext) -> None:
    cfg: PowerManagerConfig = ctx.config
    store = StateStore(cfg.state_dir or default_state_dir())
    try:
        store.ensure_dir()
    except OSError as exc:
        raise ServiceError(str(exc)) from None
    loaded = store.load()

    state_pub = ctx.publisher(keys.POWER_STATE)
    relay_pub = ctx.publisher(keys.RELAY_CMD)
    mgr = PowerManager(cfg, loaded.state, ctx.counters)
    saved = {"wall": 0.0, "socs": mgr.socs()}

    def now(stamp: int = 0) -> int:
        return ctx.clock.now_ns() or stamp

    def emit(actions: list[Action]) -> None:
        for a in [*mgr.take_notes(), *actions]:
            if isinstance(a, Command):
                relay_pub.put(RelayCommand(stamp=0, seq=0, **a.pattern.as_dict(), reason=a.reason[:200]))
                ctx.counters["relay_commands"] += 1
                ctx.event("relay_command", f"command {a.pattern.describe()}: {a.reason}", "info",
                          **a.pattern.as_dict(), reason=a.reason[:200])
            elif isinstance(a, Note):
                if a.level in ("warning", "error"):
                    ctx.message = f"{a.kind}: {a.text}"[:500]
                ctx.event(a.kind, a.text, a.level, **a.data)
        if mgr.save_now:
            save()

    def save() -> None:
        state = mgr.stored(time.time_ns(), ctx.clock.now_ns())
        mgr.save_now = False
        if state is None:
            return
        try:
            store.save(state)
        except OSError as exc:
            ctx.counters["save_errors"] += 1
            ctx.state = "degraded"
            ctx.message = f"cannot save state to {store.path}: {exc}"[:500]
            return
        saved["wall"], saved["socs"] = time.monotonic(), mgr.socs()

    def maybe_save() -> None:
        socs = mgr.socs()
        moved = max((abs((socs[p] or 0.0) - (saved["socs"].get(p) or 0.0)) for p in socs), default=0.0)
        changed = socs != saved["socs"]
        if mgr.save_now or moved >= cfg.save_soc_delta or (
                changed and time.monotonic() - saved["wall"] >= cfg.save_period_s):
            save()

    # --- inputs ---------------------------------------------------------------------------
    health = {"power_wall": 0.0, "corrupt": loaded.status == "corrupt"}

    def on_power(msg: PowerSample, _key: str) -> None:
        health["power_wall"] = time.monotonic()
        emit(mgr.on_power(msg, now(msg.stamp)))

    def check_health() -> None:
        """1 Hz: stale without io/power for 1 s; degraded while a corrupt state file is unresolved."""
        quiet = time.monotonic() - health["power_wall"]
        if quiet > 1.0:
            ctx.state = "stale"
            ctx.message = "no io/power for " + (f"{quiet:.0f} s" if health["power_wall"] else "ever so far")
        elif health["corrupt"]:
            ctx.state = "degraded"
        elif ctx.state in ("stale", "degraded"):
            ctx.state, ctx.message = "ok", ""

    def on_relays(msg: RelayState, _key: str) -> None:
        emit(mgr.on_relays(msg, now(msg.stamp)))

    def on_alarm(msg: CollapseAlarm, key: str) -> None:
        if key != keys.COLLAPSE.key(ctx.robot, pack=msg.pack):
            ctx.counters["alarm_key_mismatch"] += 1  # a collapse/battery2 key carrying pack battery1
            return
        emit(mgr.on_alarm(msg, now(msg.stamp)))

    ctx.subscribe(keys.POWER, on_power)
    ctx.subscribe(keys.RELAYS, on_relays)
    for pack in PACKS:  # the known packs only: a flood of collapse/<anything else> never reaches the manager
        ctx.subscribe(keys.COLLAPSE, on_alarm, pack=pack)

    # --- outputs --------------------------------------------------------------------------
    def publish_state() -> None:
        state_pub.put(mgr.state(ctx.clock.now_ns()))

    def resend_relays() -> None:
        if mgr.seq.commanded is not None:
            relay_pub.put(RelayCommand(stamp=0, seq=0, **mgr.seq.commanded.as_dict(), reason="periodic re-send"))

    ctx.every(cfg.state_period_s, publish_state)
    # service clock: under the simulator a repeatable run re-sends at the same steps; a restarted simulator
    # resumes from a snapshot at most 1 s old (sim.snapshot_steps) and gets a re-send once it is past it
    ctx.every(cfg.relay_resend_s, resend_relays)
    ctx.every(0.02, lambda: emit(mgr.tick(ctx.clock.now_ns())))
    ctx.every(0.1, maybe_save, sim_time=False)
    ctx.every(1.0, check_health, sim_time=False)

    # --- commands (queryable) -------------------------------------------------------------
    def on_command(query: Request) -> dict[str, Any]:
        ctx.counters["commands"] += 1
        out = commands.handle(mgr, query.payload, query.parameters, now(), state_file=str(store.path),
                              counters=dict(ctx.counters))
        ctx.counters["commands_refused"] += out.refused
        emit(out.actions)
        if out.op == "reset-soc":
            health["corrupt"] = health["corrupt"] and any(p.soc_source == "voltage" for p in mgr.packs.values())
        return out.reply

    ctx.queryable(keys.POWER_CMD, on_command)
    ctx.on_close(save)

    # --- start ----------------------------------------------------------------------------
    if loaded.status == "corrupt":
        ctx.state = "degraded"
        ctx.event("state_corrupt", loaded.message, "error", aside=str(loaded.aside))
        ctx.message = loaded.message[:500]
    elif loaded.status == "missing":
        ctx.event("state_missing", loaded.message + "; SOC from config or the packs' voltage", "warning")
    else:
        ctx.event("state_restored", f"{loaded.message}: " + ", ".join(
            f"{p} {s:.4f}" for p, s in mgr.socs().items() if s is not None) + f"; active {mgr.active_pack}", "info",
            **{p: s for p, s in mgr.socs().items() if s is not None})
    emit(mgr.start(now()))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--state-dir", help="SOC state file directory (default $STATE_DIRECTORY or ~/.local/state/hpr)")
    p.add_argument("--sources", "--configuration", dest="configuration",
                   choices=["battery", "battery+sc", "battery+fc", "battery+sc+fc"],
                   help="source configuration at start (overrides [power_manager] configuration)")
    p.add_argument("--initial-soc", action="append", default=[], metavar="PACK=SOC",
                   help="SOC of a pack that has no saved state (repeatable), e.g. battery1=0.3")
    p.add_argument("--trigger", choices=["ann", "vt", "ct"], help="which collapse alarm switches packs")


def apply_arguments(section: PowerManagerConfig, args: argparse.Namespace) -> PowerManagerConfig:
    update: dict[str, Any] = {}
    if args.state_dir:
        update["state_dir"] = args.state_dir
    if args.configuration:
        update["configuration"] = args.configuration
        update["override_saved_configuration"] = True  # an explicit flag beats the saved configuration
    if args.trigger:
        update["trigger"] = args.trigger
    if args.initial_soc:
        socs = dict(section.initial_socs)
        for item in args.initial_soc:
            pack, soc = parse_initial_soc(item)
            socs[pack] = soc
        update["initial_socs"] = socs
    if not update:
        return section
    return validate_section({**section.model_dump(), **update}, PowerManagerConfig, "command line", "power_manager")


SERVICE = ServiceDef(name=NAME, main=main, config_model=PowerManagerConfig, add_arguments=add_arguments,
                     apply_arguments=apply_arguments,
                     reads=(keys.POWER, keys.RELAYS, keys.COLLAPSE), writes=(keys.POWER_STATE, keys.RELAY_CMD),
                     serves=(keys.POWER_CMD,), events=keys.POWER_EVENTS,
                     description="source configurations, SOC per pack (eq. 82), lifetime (eq. 83), "
                                 "make-before-break switch to the backup pack")
