"""collapse_detector service: thesis Algorithm 1 per pack, with the VT and CT baselines.

Reads   io/power      (PowerSample, 100 Hz: battery1/battery2 voltage and current)
        power/state   (PowerState: each pack's CT and Kalman baselines start from the SOC the power
                       manager holds for it; a pack whose SOC the power manager resets — recharged or
                       swapped, SOC up by ≥ RESET_SOC_JUMP — is reset here too)
        liveliness health/power_manager (under the simulator, while it is live, io/power waits for
                       its states: a repeatable lockstep run whatever the two processes' pace)
Writes  collapse/<pack> (CollapseAlarm, once per window of N = 200 samples, i.e. every 1.99 s: the ANN
                       alarm and outputs, the VT/CT/KF baselines, the estimated SOC, its σ and the
                       time to the 18 V cutoff at the present load)
Serves  collapse_detector/reset (queryable; payload "battery1", "battery2" or empty = both):
        clears the window, the latched alarms and the Coulomb counter (to the payload-less
        initial SOC of the config). Latching: every alarm stays raised until such a reset.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import zenoh

from common import keys
from common.messages import PACKS, PowerSample, PowerState
from common.runner import QueryRefused, Request, ServiceContext, ServiceDef, ServiceError
from services.collapse_detector.config import CollapseConfig
from services.collapse_detector.detect import PowerSampleDetector
from services.collapse_detector.model import ModelError, check_model_files, load_model

# Under the simulator a power state is applied where the io/power stream passes its stamp + this lag:
# a fixed place in the stream, whichever process ran ahead (the power manager answers a lockstep step a
# few steps behind the simulator on a loaded host); its SOC is taken as of its stamp (detect.py), so the
# lag costs no accuracy.
APPLY_LAG_NS = 500_000_000
MAX_HELD = 100  # power states waiting for io/power (10 s at the power manager's 10 Hz): more are taken at once
# io/power samples kept back while the power manager is more than APPLY_LAG_NS behind (2 s at 100 Hz):
# past that it is taken as stalled or gone and the samples are handled without its states
MAX_WAITING = 200


def main(ctx: ServiceContext) -> None:
    cfg: CollapseConfig = ctx.config or CollapseConfig()
    try:
        det = load_model(cfg.model)
    except ModelError as exc:
        raise ServiceError(str(exc)) from None
    det_all = PowerSampleDetector(det, cfg.capacity_ah, cfg.initial_soc, cfg.gamma, cfg.vt_v, cfg.ct_soc)
    monitors = det_all.monitors
    pubs = {p: ctx.publisher(keys.COLLAPSE, pack=p) for p in PACKS}
    model_name = det_all.model_name

    def reset(pack: str, soc: float, why: str) -> None:
        det_all.reset(pack, soc)
        ctx.counters["resets"] += 1
        ctx.event("reset", f"{pack}: collapse detector reset ({why}), SOC {soc:.2f}", pack=pack)

    held: list[PowerState] = []  # power states stamped ahead of the io/power handled so far
    newest = {"stamp": -1, "state": -1}  # newest io/power handled, newest power state received
    waiting: list[PowerSample] = []  # io/power the power manager's states have not caught up with yet
    pm_alive = {"v": False}  # the power manager's health token is live: under the simulator, wait for its states

    def on_pm_token(sample: zenoh.Sample) -> None:  # Zenoh's thread: hand over
        up = sample.kind == zenoh.SampleKind.PUT
        ctx.call_soon(lambda: pm_changed(up))

    def pm_changed(up: bool) -> None:
        pm_alive["v"] = up
        if not up:  # gone: nothing more to wait for
            while waiting:
                handle_power(waiting.pop(0))

    def apply_power_state(msg: PowerState) -> None:
        for pack, soc, why in det_all.on_power_state(msg):
            ctx.counters["resets"] += 1
            ctx.event("reset", f"{pack}: {why}, SOC {soc:.2f}", stamp=msg.stamp, pack=pack)

    def on_power(msg: PowerSample, _key: str) -> None:
        """Under the simulator, while the power manager is live, a sample waits until its states reach
        the sample's stamp − APPLY_LAG_NS: then every state due before it has arrived (one publisher, in
        order), whatever the two processes' pace — a lockstep run stays repeatable on a loaded host."""
        if ctx.clock.simulated and pm_alive["v"] and (waiting or newest["state"] + APPLY_LAG_NS < msg.stamp):
            waiting.append(msg)
            if len(waiting) > MAX_WAITING:
                ctx.counters["power_state_late"] += 1
                handle_power(waiting.pop(0))
            return
        handle_power(msg)

    def release_waiting() -> None:
        while waiting and newest["state"] + APPLY_LAG_NS >= waiting[0].stamp:
            handle_power(waiting.pop(0))

    def handle_power(msg: PowerSample) -> None:
        while held and held[0].stamp + APPLY_LAG_NS < msg.stamp:  # in stamp order, at a fixed place
            apply_power_state(held.pop(0))
        newest["stamp"] = max(newest["stamp"], msg.stamp)
        was = {p: m.alarm for p, m in monitors.items()}
        stale = det_all.stale
        alarms = det_all.on_power(msg)
        if det_all.stale != stale:
            ctx.counters["stale_rejected"] = det_all.stale  # replayed/foreign sample: not windowed
            return
        ctx.counters["samples"] += 1
        for a in alarms:
            ctx.counters["windows"] += 1
            pubs[a.pack].put(a)
            if a.alarm and not was[a.pack]:
                ctx.event("collapse", f"{a.pack}: terminal-voltage collapse predicted (output {a.output1:.2f} ≥ "
                          f"γ {cfg.gamma})", level="warning", pack=a.pack, window=a.window, output1=a.output1)
        ctx.message = " ".join(f"{p}:{'ALARM' if monitors[p].alarm else 'ok'}" for p in PACKS)

    def on_power_state(msg: PowerState, _key: str) -> None:
        """Under the simulator a power state (another process than io/power) is taken at a fixed place in
        the io/power stream (before the first sample stamped APPLY_LAG_NS after it), not where it happened
        to arrive, so a lockstep run is repeatable; one that arrives after that place, or on the robot, is
        taken at once (its SOC as of its stamp)."""
        newest["state"] = max(newest["state"], msg.stamp)
        if ctx.clock.simulated and msg.stamp + APPLY_LAG_NS >= newest["stamp"] and len(held) < MAX_HELD:
            held.append(msg)
            held.sort(key=lambda s: s.stamp)
        else:
            apply_power_state(msg)
        release_waiting()

    def on_reset_query(query: Request) -> dict[str, list[str]]:
        packs = list(PACKS) if query.text in ("", "all") else [query.text]
        if any(p not in PACKS for p in packs):
            raise QueryRefused(f"unknown pack {query.text!r} (battery1, battery2 or empty)")
        for p in packs:
            reset(p, cfg.initial_soc, "reset query")
        return {"reset": packs}

    ctx.subscribe(keys.POWER, on_power)
    ctx.subscribe(keys.POWER_STATE, on_power_state)
    if ctx.clock.simulated:
        token = ctx.session.liveliness().declare_subscriber(keys.health_token(ctx.robot, "power_manager"), on_pm_token,
                                                            history=True)
        ctx.on_close(token.undeclare)
    ctx.queryable(keys.COLLAPSE_RESET, on_reset_query)
    ctx.log.info("model %s (%s features), γ %.2f", model_name, det.settings.kind, cfg.gamma)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, help="weight file (.pt)")
    p.add_argument("--gamma", type=float, help="threshold on ANN output 1")


def apply_arguments(section: CollapseConfig | None, args: argparse.Namespace) -> CollapseConfig:
    section = section or CollapseConfig()
    upd = {k: v for k, v in (("model", args.model), ("gamma", args.gamma)) if v is not None}
    return CollapseConfig.model_validate(section.model_dump() | upd) if upd else section


def check(cfg: CollapseConfig, _robot_config: object) -> None:
    try:
        check_model_files(cfg.model)
    except ModelError as exc:
        raise ServiceError(f"[collapse_detector] model: {exc}") from None


SERVICE = ServiceDef(name="collapse_detector", main=main, config_model=CollapseConfig, check=check,
                     description="battery terminal-voltage collapse detection (thesis Algorithm 1)",
                     add_arguments=add_arguments, apply_arguments=apply_arguments,
                     reads=(keys.POWER, keys.POWER_STATE), writes=(keys.COLLAPSE,), serves=(keys.COLLAPSE_RESET,))
