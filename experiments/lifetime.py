"""`hpr experiment lifetime`: thesis §5.2.5 and Table 10, the backup pack's extra hours, and endurance.

Both parts drive the default mission lap after lap in :func:`experiments.harness.run` — the
simulator's plant, motion's controller and the power manager (:class:`experiments.harness.PowerStack`):

1. Each source configuration drives the same simulated time; the Coulomb-counted SOC of the active
   pack (eq. 82) is fitted by a straight line (``models.lifetime.fit_slope``) and extrapolated to
   SOC 0 by eq. 83 (SOC_1 = 1, SOC_2 = 0, T_1 = 0; ``models.lifetime.lifetime_from_slope``), beside
   Table 10. The same run gives the hydrogen used per hour (the stack's Faraday consumption, its
   short circuits and purges, ``models.fuel_cell_system``) and the true pack drain.
2. One full discharge, battery only (as the thesis's robot battery test, §5.3.1): the collapse
   detector watches both packs, the power manager switches to the backup make-before-break, and the
   drive goes on until the backup is spent too; the hours after the switch are what the backup adds
   (thesis abstract: about 3 h). The primary's true SOC at the switch (``switch_soc``) and both
   packs' true SOC at the end (``end_soc``) come from the simulator's packs.
3. Endurance (:func:`endurance_h`): how long each configuration drives its mission until nothing can
   hold the bus — the hydrogen first (usable mass over the measured rate, down to the stack's
   0.55 bar minimum), then the packs alone. The pack budget is what the full discharge actually
   drew from both packs, spent at each configuration's measured true drain rate, scaled by the full
   discharge's own average-to-early rate ratio (the drain grows as the pack voltage falls).

``battery_current_offset_a`` puts a true offset on the primary's current sensor (the one feeding the
Coulomb counter); ``load_scale`` scales the calibrated mission load (rolling resistance, turn scrub,
electronics). The study of docs/sim.md "The thesis's fuel-cell rows" runs both.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from experiments.harness import Detector, MotionDriver, PowerStack, RunResult, run
from experiments.plotting import figure, style
from experiments.report import md_table, text_table, write_csv
from models.fuel_cell_system import usable_grams
from models.lifetime import SECONDS_PER_HOUR, fit_slope, lifetime_from_slope
from services.motion.config import MotionSection
from services.motion.mission import load as load_mission
from services.sim.plant import Plant, PlantConfig, PlantOutputs

CONFIGURATIONS = ("battery", "battery+sc", "battery+fc", "battery+sc+fc")
PACKS_ONLY = {"battery": "battery", "battery+sc": "battery+sc", "battery+fc": "battery",
              "battery+sc+fc": "battery+sc"}  # what is left on the bus once the hydrogen is gone
# Thesis Table 10 (tests/data/reference/thesis-table10-lifetime.csv): lifetime in hours. Its slopes are
# per minute (1/0.0054/60 = 3.09 h), although the CSV column says per hour (models/lifetime.py).
THESIS_LIFETIME_H = {"battery": 3.069, "battery+sc": 3.1885, "battery+fc": 12.804, "battery+sc+fc": 16.65}
THESIS_SLOPE_PER_MIN = {"battery": 0.0054, "battery+sc": 0.0052, "battery+fc": 0.0011, "battery+sc+fc": 0.001}
THESIS_BACKUP_EXTRA_H = 3.0  # abstract: "the backup battery adds about 3 h"
# docs/sim.md "The thesis's fuel-cell rows": with a 0.4 A offset on the primary's current sensor the
# mission load scaled by 0.65 gives Table 10's battery-only Coulomb-counted slope (0.0054 /min); found
# by the secant runs listed there (240 s battery-only drives: scale 1.0 → 2.235 A, 0.5 → 1.534 A true).
OFFSET_STUDY_LOAD_SCALE = 0.65
PROGRESS_STEPS = 6000  # progress report every 60 s of simulated time


def plant_config(battery_current_offset_a: float = 0.0, load_scale: float = 1.0,
                 base: PlantConfig | None = None, fc_current_limit_a: float | None = None) -> PlantConfig:
    """The plant with a true offset on battery 1's current sensor [A], the mission load scaled and
    (``fc_current_limit_a``) the stack's current capped, as by a flow-limited hydrogen supply."""
    pc = base or PlantConfig()
    if fc_current_limit_a is not None:
        pc = pc.model_copy(update={"fuel_cell": pc.fuel_cell.model_copy(update={"max_a": fc_current_limit_a})})
    errors = pc.sensors.current_errors.model_copy(update={
        "battery1_i": pc.sensors.current_errors.battery1_i.model_copy(update={"offset_a": battery_current_offset_a})})
    body = pc.body.model_copy(update={"rolling_coeff": pc.body.rolling_coeff * load_scale,
                                      "turn_torque_nm": pc.body.turn_torque_nm * load_scale})
    return pc.model_copy(update={"sensors": pc.sensors.model_copy(update={"current_errors": errors}),
                                 "body": body, "electronics_a": pc.electronics_a * load_scale})


class Probe:
    """An observer recording what the lifetime figures and rates need (pack terminal voltages, hydrogen
    left) and reporting progress every ``PROGRESS_STEPS`` steps as (simulated s, primary SOC)."""

    end_reason: str | None = None

    def __init__(self, plant: Plant, progress: Callable[[float, float], None] | None) -> None:
        self.plant = plant
        self.progress = progress

    def on_step(self, out: PlantOutputs) -> None:
        if self.progress is not None and out.step % PROGRESS_STEPS == 0:
            self.progress(out.t_s, out.soc[0])

    def sample(self, out: PlantOutputs) -> dict[str, float]:
        return {"pack_v_battery1": out.pack_v[0], "pack_v_battery2": out.pack_v[1], "h2_g": self.plant.fuel_cell.h2_g}


@dataclass
class DriveRun:
    """One lifetime run: the harness result, the power manager's view of it and the sources' tallies."""

    sources: str
    result: RunResult
    power: PowerStack | None
    h2_used_g: float = 0.0
    h2_usable_g: float = 0.0
    fc_purges: int = 0
    fc_short_circuits: int = 0
    fc_shutdown: str = ""
    sc_over_voltage_s: float = 0.0
    sc_damage: float = 0.0
    sc_max_v: float = 0.0
    clamp_wh: float = 0.0  # regeneration the TVS clamp burnt (nothing could absorb it)
    diode_wh: float = 0.0  # D1/D2 forward loss
    soc0: tuple[float, float] = (1.0, 1.0)
    steady_from_s: float = 0.0  # the stack's start-up: rates are fitted after it
    to_spent: bool = False  # driven until the packs were spent (the full discharge)
    switch_t_s: float | None = None
    switch_soc: float | None = None
    alarms: list[tuple[float, str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def soc_slope_per_h(self, pack: str = "battery1") -> float:
        """Straight-line fit of the Coulomb-counted SOC over time (eq. 83's a), per hour."""
        t_h = [t / SECONDS_PER_HOUR for t in self.result.trace["t_s"]]
        slope = fit_slope(t_h, self.result.trace[f"soc_cc_{pack}"])
        if slope is None:
            raise ValueError(f"not enough samples of {pack} to fit a slope")
        return slope

    @property
    def hours(self) -> float:
        return self.result.totals.seconds / SECONDS_PER_HOUR

    def _steady_slope_per_h(self, column: str) -> float:
        tr = self.result.trace
        pts = [(t / SECONDS_PER_HOUR, y) for t, y in zip(tr["t_s"], tr[column], strict=True) if t >= self.steady_from_s]
        slope = fit_slope([p[0] for p in pts], [p[1] for p in pts]) if len(pts) >= 2 else None
        return 0.0 if slope is None else slope

    @property
    def drain_per_h(self) -> float:
        """True SOC drawn from the packs per hour of driving (the simulator's packs; after the stack's start-up).

        A run that ends with the packs spent: the SOC both gave over its hours; a configuration run (one
        pack): the least-squares slope of the primary's true SOC."""
        if self.to_spent:
            used = sum(s0 - s1 for s0, s1 in zip(self.soc0, self.result.end_soc, strict=True))
            return used / self.hours if self.hours > 0 else 0.0
        return -self._steady_slope_per_h("soc_battery1")

    @property
    def h2_g_per_h(self) -> float:
        """Hydrogen drawn from the supply per hour once the stack runs (Faraday + short circuits + purges)."""
        return -self._steady_slope_per_h("h2_g") if self.h2_used_g > 0 else 0.0

    def detach(self) -> DriveRun:
        """The run without the live power stack (a plain record that pickles across processes)."""
        self.power = None
        return self


def lifetime_h(slope_per_h: float) -> float:
    """Eq. 83 with SOC_1 = 1, SOC_2 = 0, T_1 = 0 (thesis §5.2.5); ∞ when the pack does not discharge."""
    life = lifetime_from_slope(slope_per_h)
    return math.inf if life is None else life


def drive(sources: str, duration_s: float, *, initial_soc: dict[str, float] | None = None,
          detector: Detector | None = None, stop_when_spent: bool = False, record_every_s: float = 1.0,
          motion: MotionSection | None = None, plant_config: PlantConfig | None = None,
          progress: Callable[[float, float], None] | None = None) -> DriveRun:
    """Drive the default mission lap after lap with ``sources`` for ``duration_s`` of simulated time
    (or until both packs are spent, with ``stop_when_spent``)."""
    socs = {"battery1": 1.0, "battery2": 1.0, **(initial_soc or {})}
    pc = (plant_config or PlantConfig()).model_copy(update={"sources": sources, "soc_battery1": socs["battery1"],
                                                            "soc_battery2": socs["battery2"]})
    plant = Plant(pc)
    mcfg = motion or MotionSection()
    power = PowerStack(plant, sources, socs, detector=detector, stop_when_spent=stop_when_spent)
    driver = MotionDriver(mcfg, load_mission(mcfg.mission), plant, laps=None)
    res = run(plant, driver, [power, Probe(plant, progress)], duration_s=duration_s, record_every_s=record_every_s)
    fc, sc = plant.fuel_cell, plant.supercap
    return DriveRun(sources, res, power, h2_used_g=fc.hydrogen_used_g, h2_usable_g=usable_grams(fc.p.hydrogen),
                    fc_purges=fc.purges, fc_short_circuits=fc.short_circuits, fc_shutdown=fc.shutdown_reason,
                    sc_over_voltage_s=sc.over_voltage_s, sc_damage=sc.damage, sc_max_v=sc.max_v,
                    clamp_wh=plant.ledger.clamp_j / 3600.0, diode_wh=plant.ledger.diode_j / 3600.0,
                    soc0=(socs["battery1"], socs["battery2"]), switch_t_s=power.switch_t_s,
                    steady_from_s=fc.sys.startup_s if "fc" in sources.split("+") else 0.0, to_spent=stop_when_spent,
                    switch_soc=power.switch_soc, alarms=list(power.alarms), notes=list(power.notes))


def collapse_detector_factory(gamma: float | None = None) -> Detector:
    """Algorithm 1 over both packs with the shipped default model, exactly as the collapse_detector
    service runs it (PowerSampleDetector): PowerSample → CollapseAlarm per completed window."""
    from services.collapse_detector.detect import GAMMA, PowerSampleDetector
    from services.collapse_detector.model import load_model

    return PowerSampleDetector(load_model(None), gamma=GAMMA if gamma is None else gamma)


def full_discharge(max_hours: float = 12.0, progress=None, initial_soc: dict[str, float] | None = None,
                   plant_config: PlantConfig | None = None) -> DriveRun:
    return drive("battery", max_hours * SECONDS_PER_HOUR, detector=collapse_detector_factory(), stop_when_spent=True,
                 initial_soc=initial_soc, record_every_s=10.0, progress=progress, plant_config=plant_config)


def _hours(t_s: float | None) -> float | None:
    return None if t_s is None else round(t_s / SECONDS_PER_HOUR, 3)


def endurance_h(run: DriveRun, packs_only: DriveRun, budget_soc: float, rate_factor: float) -> tuple[float, str]:
    """M9: hours the configuration drives until nothing can hold the bus, and what ran out (module docstring, 3).

    ``budget_soc``: true SOC the two packs can give (from the full discharge); ``rate_factor``: the full
    discharge's average drain over the short run's early drain, applied to every configuration's
    measured drain. Phase 1: the stack and the packs until the usable hydrogen is gone
    (usable g / g per h); phase 2: the packs alone at ``packs_only``'s drain.
    """
    drain = run.drain_per_h * rate_factor
    h2_rate = run.h2_g_per_h
    if h2_rate <= 0.0:
        return (budget_soc / drain if drain > 0 else math.inf), "packs"
    t_h2 = run.h2_usable_g / h2_rate
    if drain * t_h2 >= budget_soc:
        return budget_soc / drain, "packs (hydrogen left)"
    rest = budget_soc - drain * t_h2
    return t_h2 + rest / (packs_only.drain_per_h * rate_factor), "hydrogen, then packs"


def _config_run(name: str, duration_s: float, pc: PlantConfig, queue) -> DriveRun:
    def progress(t: float, soc: float) -> None:
        if queue is not None:
            queue.put((name, t, duration_s, soc))
    return drive(name, duration_s, plant_config=pc, progress=progress).detach()


def _discharge_run(max_hours: float, initial_soc: dict[str, float] | None, pc: PlantConfig, queue) -> DriveRun:
    def progress(t: float, soc: float) -> None:
        if queue is not None:
            queue.put(("full discharge", t, max_hours * SECONDS_PER_HOUR, soc))
    return full_discharge(max_hours, progress, initial_soc, plant_config=pc).detach()


def _configs_in_turn(duration_s: float, pc: PlantConfig, queue) -> dict[str, DriveRun]:
    return {c: _config_run(c, duration_s, pc, queue) for c in CONFIGURATIONS}


def configurations(duration_s: float, progress=None, plant_config: PlantConfig | None = None) -> dict[str, DriveRun]:
    return {c: drive(c, duration_s, progress=progress, plant_config=plant_config) for c in CONFIGURATIONS}


def experiment(duration_s: float = 1200.0, *, full: bool = True, max_hours: float = 12.0,
               initial_soc: dict[str, float] | None = None, out: Path | None = None, progress=None,
               battery_current_offset_a: float = 0.0, load_scale: float | None = None, jobs: int = 2,
               fc_current_limit_a: float | None = None) -> dict:
    """The four configurations and (``full``) the full discharge; ``jobs`` 2 runs the full discharge in
    a second process beside the configurations. ``progress(label, t_s, total_s, soc)`` is called
    every minute of simulated time of each run. ``load_scale`` None: 1, or the study's 0.65 with an offset."""
    t0 = time.monotonic()
    if load_scale is None:
        load_scale = OFFSET_STUDY_LOAD_SCALE if battery_current_offset_a else 1.0
    pc = plant_config(battery_current_offset_a, load_scale, fc_current_limit_a=fc_current_limit_a)
    runs, discharge = _run_all(duration_s, full, max_hours, initial_soc, pc, progress, jobs)
    result: dict = {}
    budget, factor = _pack_budget(runs, discharge)
    for name, r in runs.items():
        slope = r.soc_slope_per_h()
        tot = r.result.totals
        life = lifetime_from_slope(slope)
        endurance, limit = endurance_h(r, runs[PACKS_ONLY[name]], budget, factor)
        speed = tot.distance_m / tot.seconds if tot.seconds > 0 else 0.0
        result[name] = {"lifetime_h": None if life is None else round(life, 3),
                        "soc_slope_per_h": round(slope, 6), "thesis_lifetime_h": THESIS_LIFETIME_H[name],
                        "distance_m": round(tot.distance_m, 1),
                        "energy_wh": {k: round(v, 3) for k, v in tot.energy_wh.items()},
                        "min_bus_v": round(tot.min_bus_v, 2),
                        "endurance_h": round(endurance, 3),
                        "h2_g_per_h": round(r.h2_g_per_h, 4),
                        "distance_to_empty_m": round(endurance * SECONDS_PER_HOUR * speed, 0),
                        "endurance_limit": limit,
                        "true_soc_slope_per_h": round(-r.drain_per_h, 6),
                        "regen_wh": round(tot.motor_regen_j / 3600.0, 3), "clamp_wh": round(r.clamp_wh, 3),
                        "diode_wh": round(r.diode_wh, 3),
                        "h2_usable_g": round(r.h2_usable_g, 2) if "fc" in name else 0.0,
                        "fc_purges": r.fc_purges, "fc_short_circuits": r.fc_short_circuits,
                        **_supercap_rating(r)}
    if discharge is not None:
        tot = discharge.result.totals
        switch = discharge.switch_t_s
        result["backup_extra_h"] = _hours(tot.seconds - switch) if switch is not None else None
        result["full_discharge"] = {
            "switch_h": _hours(switch),
            "switch_soc": None if discharge.switch_soc is None else round(discharge.switch_soc, 4),
            "end_h": _hours(tot.seconds), "end_reason": discharge.result.end_reason,
            "end_soc": {p: round(s, 4) for p, s in zip(("battery1", "battery2"), discharge.result.end_soc,
                                                       strict=True)},
            "alarms": [{"t_h": _hours(t), "pack": p, "method": m} for t, p, m in discharge.alarms],
            "min_bus_v": round(tot.min_bus_v, 2), "distance_m": round(tot.distance_m, 1),
            "thesis_backup_extra_h": THESIS_BACKUP_EXTRA_H,
        }
    result["pack_budget_soc"] = round(budget, 4)
    result["battery_current_offset_a"] = battery_current_offset_a
    result["load_scale"] = load_scale
    result["fc_current_limit_a"] = pc.fuel_cell.max_a
    result["duration_s"] = duration_s
    result["wall_s"] = round(time.monotonic() - t0, 1)
    if out is not None:
        write_outputs(out, result, runs, discharge)
    return result


def _supercap_rating(r: DriveRun) -> dict:
    """Time above the rating, damage fraction and peak voltage of the supercapacitor, when it is on the bus."""
    if "sc" not in r.sources.split("+"):
        return {"supercap_over_voltage_s": None, "supercap_damage": None, "supercap_max_v": None}
    return {"supercap_over_voltage_s": round(r.sc_over_voltage_s, 1), "supercap_damage": float(f"{r.sc_damage:.3g}"),
            "supercap_max_v": round(r.sc_max_v, 2)}


def _pack_budget(runs: dict[str, DriveRun], discharge: DriveRun | None) -> tuple[float, float]:
    """(true SOC both packs give until the end, average-to-early drain ratio) from the full discharge.

    Without a full discharge: both packs to SOC 0 at the battery-only run's drain (ratio 1).
    """
    if discharge is None or discharge.hours <= 0 or runs["battery"].drain_per_h <= 0:
        return 2.0, 1.0
    budget = sum(s0 - s1 for s0, s1 in zip(discharge.soc0, discharge.result.end_soc, strict=True))
    return budget, discharge.drain_per_h / runs["battery"].drain_per_h


def _run_all(duration_s: float, full: bool, max_hours: float, initial_soc: dict[str, float] | None,
             pc: PlantConfig, progress, jobs: int) -> tuple[dict[str, DriveRun], DriveRun | None]:
    if jobs < 2 or not full:
        def local(label: str, total: float):
            return None if progress is None else (lambda t, soc: progress(label, t, total, soc))
        runs = {c: drive(c, duration_s, plant_config=pc, progress=local(c, duration_s)) for c in CONFIGURATIONS}
        discharge = full_discharge(max_hours, local("full discharge", max_hours * SECONDS_PER_HOUR), initial_soc,
                                   plant_config=pc) if full else None
        return runs, discharge
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads
    with ctx.Manager() as manager, ProcessPoolExecutor(2, mp_context=ctx) as pool:
        queue = manager.Queue()
        f_dis = pool.submit(_discharge_run, max_hours, initial_soc, pc, queue)
        f_cfg = pool.submit(_configs_in_turn, duration_s, pc, queue)
        while not (f_dis.done() and f_cfg.done()):
            try:
                msg = queue.get(timeout=0.5)
            except Exception:  # queue.Empty through the manager proxy
                continue
            if progress is not None:
                progress(*msg)
        return f_cfg.result(), f_dis.result()


def _rows(result: dict) -> tuple[list[str], list[list[str]]]:
    head = ["configuration", "SOC slope /min", "Table 10 /min", "eq. 83 lifetime h", "Table 10 h",
            "endurance h", "H2 g/h", "to empty km", "battery Wh", "fuel cell Wh", "supercap Wh"]
    rows = []
    for name in CONFIGURATIONS:
        r = result[name]
        rows.append([name, f"{-r['soc_slope_per_h'] / 60:.5f}", f"{THESIS_SLOPE_PER_MIN[name]:.4f}",
                     "∞" if r["lifetime_h"] is None else f"{r['lifetime_h']:.3f}", f"{THESIS_LIFETIME_H[name]:.3f}",
                     f"{r['endurance_h']:.2f}", f"{r['h2_g_per_h']:.2f}", f"{r['distance_to_empty_m'] / 1000:.1f}",
                     f"{r['energy_wh']['battery1']:.2f}", f"{r['energy_wh']['fuel_cell']:.2f}",
                     f"{r['energy_wh']['supercap']:.2f}"])
    return head, rows


def _discharge_lines(result: dict) -> list[str]:
    fd = result["full_discharge"]
    return [f"- switch to battery2 at {fd['switch_h']} h with battery1 at {fd['switch_soc']} true SOC; end at "
            f"{fd['end_h']} h ({fd['end_reason']}) with true SOC {fd['end_soc']}",
            f"- the backup adds {result['backup_extra_h']} h (thesis: about {THESIS_BACKUP_EXTRA_H:g} h)",
            f"- minimum bus voltage {fd['min_bus_v']} V; alarms: "
            + (", ".join(f"{a['pack']}/{a['method']} at {a['t_h']} h" for a in fd["alarms"]) or "none")]


def summary(result: dict) -> str:
    """What ``hpr experiment lifetime`` prints: an aligned table and the full discharge's lines."""
    head, rows = _rows(result)
    lines = [f"Lifetime (eq. 83), endurance and hydrogen per configuration, {result['duration_s']:.0f} s each "
             f"(battery-1 current-sensor offset {result['battery_current_offset_a']:g} A, "
             f"load × {result['load_scale']:g}, stack current limit {result['fc_current_limit_a']:g} A)", "",
             text_table(head, rows)]
    if "full_discharge" in result:
        lines += ["", "Full discharge with collapse detection and the switch to the backup:", *_discharge_lines(result)]
    lines += ["", f"wall time {result['wall_s']:.0f} s"]
    return "\n".join(lines)


def write_outputs(out: Path, result: dict, runs: dict[str, DriveRun], discharge: DriveRun | None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    head, rows = _rows(result)
    write_csv(out / "lifetime.csv", head, rows)
    md = [f"# Battery lifetime (eq. 83) and endurance per source configuration, {result['duration_s']:.0f} s of "
          "driving each", "", md_table(head, rows)]
    if discharge is not None:
        md += ["", "## Full discharge with collapse detection and the switch to the backup", "",
               *_discharge_lines(result)]
    (out / "lifetime.md").write_text("\n".join(md) + "\n")
    (out / "lifetime.json").write_text(json.dumps(result, indent=2))
    _plots(out, result, runs, discharge)


def _plots(out: Path, result: dict, runs: dict[str, DriveRun], discharge: DriveRun | None) -> None:
    with figure(out / "fig83_soc.png", figsize=(7, 4), title="Battery SOC per configuration (as thesis Fig. 83)") as ax:
        for name, r in runs.items():
            ax[0].plot([t / 60 for t in r.result.trace["t_s"]], r.result.trace["soc_cc_battery1"], label=name)
        style(ax[0], xlabel="time [min]", ylabel="battery SOC (Coulomb counting, eq. 82)", grid=True, legend=True)
    _fig84(out, result)
    if discharge is not None:
        _full_discharge_figure(out, discharge)


def _fig84(out: Path, result: dict) -> None:
    """Eq. 83 lifetime (simulation and Table 10) and the system endurance, log axis, every bar labelled."""
    names = list(CONFIGURATIONS)
    series = [("eq. 83 lifetime (simulation)", [result[n]["lifetime_h"] for n in names], "tab:blue"),
              ("eq. 83 lifetime (thesis Table 10)", [THESIS_LIFETIME_H[n] for n in names], "tab:orange"),
              ("endurance: until nothing holds the bus", [result[n]["endurance_h"] for n in names], "tab:green")]
    finite = [v for _l, vals, _c in series for v in vals if v is not None and math.isfinite(v) and v > 0]
    top = max(finite) * 4.0
    with figure(out / "fig84_lifetime.png", figsize=(8, 4.5),
                title="Battery lifetime (as thesis Fig. 84) and system endurance") as ax:
        a = ax[0]
        width = 0.27
        for j, (label, vals, color) in enumerate(series):
            xs = [x + (j - 1) * width for x in range(len(names))]
            heights = [top if v is None else v for v in vals]
            a.bar(xs, heights, width, label=label, color=color)
            for x, v, h in zip(xs, vals, heights, strict=True):
                text = "∞" if v is None else (f"{v:.0f} h" if v >= 100 else f"{v:.3g} h")
                a.text(x, h * 1.08, text, ha="center", va="bottom", fontsize=7, rotation=90)
        a.set_yscale("log")
        a.set_ylim(0.5, top * 8)
        a.set_xticks(list(range(len(names))), names)
        style(a, ylabel="hours (log scale)", legend=True, fontsize=7, loc="upper left")


def _full_discharge_figure(out: Path, discharge: DriveRun) -> None:
    """SOC and terminal voltage of both packs, the VT/CT/ANN alarms and the switch-over, and a zoom on
    the primary's voltage collapse around the switch."""
    tr = discharge.result.trace
    t = [x / SECONDS_PER_HOUR for x in tr["t_s"]]
    markers = {"ann": ("tab:red", "-"), "vt": ("tab:purple", ":"), "ct": ("tab:brown", "-.")}
    switch_h = None if discharge.switch_t_s is None else discharge.switch_t_s / SECONDS_PER_HOUR
    with figure(out / "full_discharge.png", 3, figsize=(8, 8.5),
                title="Full discharge: primary, collapse alarms, switch-over, backup") as ax:
        for pack, color in (("battery1", "tab:blue"), ("battery2", "tab:green")):
            ax[0].plot(t, tr[f"soc_{pack}"], color=color, label=f"{pack} SOC (true)")
            ax[0].plot(t, tr[f"soc_cc_{pack}"], color=color, ls="--", lw=0.8, label=f"{pack} SOC (eq. 82)")
            for a in ax[1:]:
                a.plot(t, tr[f"pack_v_{pack}"], color=color, lw=0.9, label=f"{pack} terminal voltage")
        for a in ax[1:]:
            a.plot(t, tr["bus_v"], color="0.5", lw=0.6, label="bus")
        seen = set()
        for t_s, pack, method in discharge.alarms:
            color, ls = markers.get(method, ("k", "-"))
            label = f"{method.upper()} alarm" if method not in seen else None
            seen.add(method)
            for a in ax:
                a.axvline(t_s / SECONDS_PER_HOUR, color=color, ls=ls, lw=1.0, label=label if a is ax[1] else None)
            ax[1].annotate(f"{method.upper()} {pack[-1]}", (t_s / SECONDS_PER_HOUR, 17.0), fontsize=7, rotation=90,
                           color=color, va="bottom", ha="right")
        if switch_h is not None:
            for a in ax:
                a.axvline(switch_h, color="k", ls="--", lw=1.2, label="switch-over" if a is ax[0] else None)
            ax[2].set_xlim(max(0.0, switch_h - 0.25), switch_h + 0.05)  # the knee below ≈ 10 % SOC, the switch
        ax[1].set_ylim(16.0, max(26.0, max(tr["bus_v"]) + 0.5))
        ax[2].set_ylim(20.5, 24.5)
        style(ax[0], ylabel="SOC", grid=True, legend=True, fontsize=7)
        style(ax[1], xlabel="time [h]", ylabel="voltage [V]", grid=True, legend=True, fontsize=7, ncol=2)
        style(ax[2], xlabel="time [h]", ylabel="voltage [V]", title="zoom: the primary's collapse and the switch",
              grid=True)
