"""collapse_detector service: thesis Algorithm 1 per pack, with the VT and CT baselines.

Reads   io/power      (PowerSample, 100 Hz: battery1/battery2 voltage and current)
        power/state   (PowerState: each pack's CT and Kalman baselines start from the SOC the power
                       manager holds for it; a pack whose SOC the power manager resets — recharged or
                       swapped, SOC up by ≥ RESET_SOC_JUMP — is reset here too)
        liveliness health/power_manager (under the simulator, while it is live, io/power waits for
                       its states: a repeatable lockstep run whatever the two processes' pace;
                       the ordering is services/collapse_detector/lockstep.py)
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
from services.collapse_detector.lockstep import Lockstep, Step
from services.collapse_detector.model import ModelError, check_model_files, load_model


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

    # under the simulator, where each power state falls in the io/power stream (services/collapse_detector/lockstep.py)
    order: Lockstep[PowerSample, PowerState] = Lockstep(simulated=ctx.clock.simulated)

    def on_pm_token(sample: zenoh.Sample) -> None:  # Zenoh's thread: hand over
        up = sample.kind == zenoh.SampleKind.PUT
        ctx.call_soon(lambda: take(order.peer(up)))

    def take(steps: list[Step[PowerSample, PowerState]]) -> None:
        for step in steps:
            if step[0] == "state":
                apply_power_state(step[1])
            else:
                handle_power(step[1])
        if order.late:
            ctx.counters["power_state_late"] = order.late

    def apply_power_state(msg: PowerState) -> None:
        for pack, soc, why in det_all.on_power_state(msg):
            ctx.counters["resets"] += 1
            ctx.event("reset", f"{pack}: {why}, SOC {soc:.2f}", stamp=msg.stamp, pack=pack)

    def handle_power(msg: PowerSample) -> None:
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

    def on_reset_query(query: Request) -> dict[str, list[str]]:
        packs = list(PACKS) if query.text in ("", "all") else [query.text]
        if any(p not in PACKS for p in packs):
            raise QueryRefused(f"unknown pack {query.text!r} (battery1, battery2 or empty)")
        for p in packs:
            reset(p, cfg.initial_soc, "reset query")
        return {"reset": packs}

    ctx.subscribe(keys.POWER, lambda msg, _key: take(order.sample(msg)))
    ctx.subscribe(keys.POWER_STATE, lambda msg, _key: take(order.state(msg)))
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
