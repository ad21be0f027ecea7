"""The whole robot in one loop, without the bus: the simulator's plant, the motion controller,
the power manager and the collapse detector — the same pure modules the services wire to Zenoh.

Used by `hpr experiment lifetime` (hours of simulated driving in minutes of wall time) and by
tests that need the stack's logic over long horizons. Each step k (Δ = 0.01 s, models.md):

    plant.step(u_k) → PowerSample/RelayState (the sim's MessageFactory, as on the bus)
      → power manager (eq. 82 SOC, eq. 83 lifetime, relay commands → plant relays)
      → collapse detector (Algorithm 1 windows → alarms → power manager switch-over)
      → motion (GPS fix, encoder speeds → IOSFL + KF + GPC → u_{k+1})

The mission is driven lap after lap for as long as the run lasts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.messages import CollapseAlarm, PowerSample
from services.motion.config import MotionSection
from services.motion.controller import MotionController
from services.motion.mission import Mission
from services.motion.mission import load as load_mission
from services.power_manager.config import PowerManagerConfig
from services.power_manager.manager import PowerManager
from services.power_manager.switchover import Command, Note
from services.sim.bus_io import MessageFactory
from services.sim.plant import Plant, PlantConfig

NS_PER_S = 1_000_000_000
RELAY_TICK_STEPS = 10   # io/relays at 10 Hz, as the sim publishes it
STATE_TICK_STEPS = 10   # power manager tick at 10 Hz (its power/state period)

# A detector: PowerSample → CollapseAlarm messages (zero or more per sample).
Detector = Callable[[PowerSample], list[CollapseAlarm]]


@dataclass
class Trace:
    """One sample per ``record_every_s`` of simulated time."""

    t_s: list[float] = field(default_factory=list)
    soc_cc: dict[str, list[float]] = field(default_factory=lambda: {"battery1": [], "battery2": []})
    soc_true: dict[str, list[float]] = field(default_factory=lambda: {"battery1": [], "battery2": []})
    pack_i: dict[str, list[float]] = field(default_factory=lambda: {"battery1": [], "battery2": []})
    bus_v: list[float] = field(default_factory=list)


@dataclass
class RunResult:
    sources: str
    duration_s: float
    distance_m: float
    laps: int
    trace: Trace
    energy_wh: dict[str, float]
    switch_t_s: float | None
    alarms: list[tuple[float, str, str]]  # (t, pack, method)
    end_reason: str
    min_bus_v: float
    notes: list[str]

    def soc_slope_per_h(self, pack: str = "battery1", t_from_s: float = 0.0, t_to_s: float | None = None) -> float:
        """Straight-line fit of the Coulomb-counted SOC over time (thesis eq. 83), per hour."""
        t = np.asarray(self.trace.t_s)
        s = np.asarray(self.trace.soc_cc[pack])
        sel = (t >= t_from_s) & (t <= (t_to_s if t_to_s is not None else math.inf))
        if sel.sum() < 2:
            raise ValueError(f"not enough samples of {pack} to fit a slope")
        slope, _ = np.polyfit(t[sel] / 3600.0, s[sel], 1)
        return float(slope)


def lifetime_h(slope_per_h: float) -> float:
    """Eq. 83 with SOC_1 = 1, SOC_2 = 0, T_1 = 0 (thesis §5.2.5): T_2 = (SOC_2 − SOC_1)/slope."""
    return (0.0 - 1.0) / slope_per_h if slope_per_h < 0 else math.inf


def run(sources: str, duration_s: float, *, initial_soc: dict[str, float] | None = None,
        mission: Mission | None = None, motion: MotionSection | None = None,
        power: PowerManagerConfig | None = None, detector: Detector | None = None,
        plant_config: PlantConfig | None = None, record_every_s: float = 1.0,
        stop_when_all_collapsed: bool = False, progress: Callable[[float], None] | None = None) -> RunResult:
    """Drive the mission with ``sources`` for ``duration_s`` of simulated time (or until both packs are
    spent, with ``stop_when_all_collapsed``)."""
    socs = {"battery1": 1.0, "battery2": 1.0, **(initial_soc or {})}
    pc = plant_config or PlantConfig()
    pc = pc.model_copy(update={"sources": sources, "soc_battery1": socs["battery1"], "soc_battery2": socs["battery2"]})
    plant = Plant(pc)
    dt = pc.dt_s
    mcfg = motion or MotionSection()
    mission = mission or load_mission(mcfg.mission)
    ctrl = MotionController(mcfg, mission)
    pcfg = (power or PowerManagerConfig()).model_copy(update={"configuration": sources, "initial_socs": socs})
    pm = PowerManager(pcfg)
    factory = MessageFactory(dt, (pc.origin_lat_deg, pc.origin_lon_deg, pc.origin_alt_m), lockstep=True)
    trace = Trace()
    notes: list[str] = []
    alarms: list[tuple[float, str, str]] = []
    alarmed: set[tuple[str, str]] = set()
    switch_t: float | None = None
    energy = {"battery1": 0.0, "battery2": 0.0, "supercap": 0.0, "fuel_cell": 0.0}
    min_bus = math.inf
    laps = 0
    distance = 0.0
    last_xy: tuple[float, float] | None = None
    record_every = max(1, int(round(record_every_s / dt)))
    u_l = u_r = 0.0
    end_reason = "duration"

    def apply(actions: list) -> None:
        nonlocal switch_t
        for a in actions:
            if isinstance(a, Command):
                p = a.pattern
                plant.set_relays(p.battery1, p.battery2, p.supercap, p.fuel_cell)
            elif isinstance(a, Note):
                notes.append(f"{k * dt:9.2f} s {a.kind}: {a.text}")
                if a.kind == "switched" and switch_t is None:
                    switch_t = k * dt

    k = 0
    apply(pm.start(0))
    steps = int(round(duration_s / dt))
    for k in range(1, steps + 1):
        out = plant.step(u_l, u_r)
        now = factory.stamp(out)
        sample = factory.power(out)
        apply(pm.on_power(sample, now))
        if k % RELAY_TICK_STEPS == 0:
            rs = factory.relays(out, force=True)
            if rs is not None:
                apply(pm.on_relays(rs, now))
        if k % STATE_TICK_STEPS == 0:
            apply(pm.tick(now))
        if detector is not None:
            for alarm in detector(sample):
                for method, raised in (("ann", alarm.alarm), ("vt", alarm.vt_alarm), ("ct", alarm.ct_alarm)):
                    if raised and (alarm.pack, method) not in alarmed:
                        alarmed.add((alarm.pack, method))
                        alarms.append((k * dt, alarm.pack, method))
                apply(pm.on_alarm(alarm, now))
        for i, name in enumerate(("battery1", "battery2")):
            energy[name] += out.pack_v[i] * out.pack_i[i] * dt / 3600.0
        energy["supercap"] += out.sc_v * out.sc_i * dt / 3600.0
        energy["fuel_cell"] += out.fc_v * out.fc_i * dt / 3600.0
        min_bus = min(min_bus, out.bus_v)
        if last_xy is not None:
            distance += math.hypot(out.x_m - last_xy[0], out.y_m - last_xy[1])
        last_xy = (out.x_m, out.y_m)
        if out.gps is not None and out.gps.valid:
            ctrl.on_position(out.gps.e_m, out.gps.n_m)
        res = ctrl.step(out.left_rad_s, out.right_rad_s, dt, out.sensed_bus_v)
        u_l, u_r = res.left_v, res.right_v
        if ctrl.done:  # next lap: the path is a loop
            laps += 1
            ctrl.set_mission(mission)
        if k % record_every == 0:
            t = k * dt
            trace.t_s.append(t)
            for i, name in enumerate(("battery1", "battery2")):
                soc = pm.packs[name].soc
                trace.soc_cc[name].append(soc if soc is not None else math.nan)
                trace.soc_true[name].append(out.soc[i])
                trace.pack_i[name].append(out.pack_i[i])
            trace.bus_v.append(out.bus_v)
            if progress is not None and k % (record_every * 600) == 0:
                progress(t)
        if out.brownout:
            end_reason = "brownout"
            break
        if stop_when_all_collapsed and all(p.collapsed for p in pm.packs.values()):
            end_reason = "both packs collapsed"
            break
        if stop_when_all_collapsed and pm.packs[pm.active_pack].collapsed and switch_t is not None \
                and min(out.soc) <= 0.0:
            end_reason = "backup exhausted"
            break
    return RunResult(sources=sources, duration_s=k * dt, distance_m=distance, laps=laps, trace=trace,
                     energy_wh=energy, switch_t_s=switch_t, alarms=alarms, end_reason=end_reason,
                     min_bus_v=min_bus, notes=notes)
