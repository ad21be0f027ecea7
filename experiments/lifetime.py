"""`hpr experiment lifetime`: thesis §5.2.5 and Table 10, plus the backup pack's extra hours.

Both parts drive the default mission lap after lap in :func:`experiments.harness.run` — the
simulator's plant, motion's controller and the power manager (:class:`experiments.harness.PowerStack`):

1. Each source configuration drives the same simulated time; the Coulomb-counted SOC of the active
   pack (eq. 82) is fitted by a straight line (``models.lifetime.fit_slope``) and extrapolated to
   SOC 0 by eq. 83 (SOC_1 = 1, SOC_2 = 0, T_1 = 0; ``models.lifetime.lifetime_from_slope``), beside
   Table 10.
2. One full discharge, battery only (as the thesis's robot battery test, §5.3.1): the collapse
   detector watches both packs, the power manager switches to the backup make-before-break, and the
   drive goes on until the backup is spent too; the hours after the switch are what the backup adds
   (thesis abstract: about 3 h). The primary's true SOC at the switch (``switch_soc``) and both
   packs' true SOC at the end (``end_soc``) come from the simulator's packs.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from experiments.harness import Detector, MotionDriver, PowerStack, RunResult, run
from experiments.plotting import figure, style
from experiments.report import md_table, write_csv
from models.lifetime import SECONDS_PER_HOUR, fit_slope, lifetime_from_slope
from services.motion.config import MotionSection
from services.motion.mission import load as load_mission
from services.sim.plant import Plant, PlantConfig

CONFIGURATIONS = ("battery", "battery+sc", "battery+fc", "battery+sc+fc")
# Thesis Table 10 (tests/data/reference/thesis-table10-lifetime.csv): lifetime in hours. Its slopes are
# per minute (1/0.0054/60 = 3.09 h), although the CSV column says per hour (models/lifetime.py).
THESIS_LIFETIME_H = {"battery": 3.069, "battery+sc": 3.1885, "battery+fc": 12.804, "battery+sc+fc": 16.65}
THESIS_SLOPE_PER_MIN = {"battery": 0.0054, "battery+sc": 0.0052, "battery+fc": 0.0011, "battery+sc+fc": 0.001}
THESIS_BACKUP_EXTRA_H = 3.0  # abstract: "the backup battery adds about 3 h"


@dataclass
class DriveRun:
    """One lifetime run: the harness result and the power manager's view of it."""

    sources: str
    result: RunResult
    power: PowerStack

    def soc_slope_per_h(self, pack: str = "battery1") -> float:
        """Straight-line fit of the Coulomb-counted SOC over time (eq. 83's a), per hour."""
        t_h = [t / SECONDS_PER_HOUR for t in self.result.trace["t_s"]]
        slope = fit_slope(t_h, self.result.trace[f"soc_cc_{pack}"])
        if slope is None:
            raise ValueError(f"not enough samples of {pack} to fit a slope")
        return slope


def lifetime_h(slope_per_h: float) -> float:
    """Eq. 83 with SOC_1 = 1, SOC_2 = 0, T_1 = 0 (thesis §5.2.5); ∞ when the pack does not discharge."""
    life = lifetime_from_slope(slope_per_h)
    return math.inf if life is None else life


def drive(sources: str, duration_s: float, *, initial_soc: dict[str, float] | None = None,
          detector: Detector | None = None, stop_when_spent: bool = False, record_every_s: float = 1.0,
          motion: MotionSection | None = None, plant_config: PlantConfig | None = None,
          progress: Callable[[float], None] | None = None) -> DriveRun:
    """Drive the default mission lap after lap with ``sources`` for ``duration_s`` of simulated time
    (or until both packs are spent, with ``stop_when_spent``)."""
    socs = {"battery1": 1.0, "battery2": 1.0, **(initial_soc or {})}
    pc = (plant_config or PlantConfig()).model_copy(update={"sources": sources, "soc_battery1": socs["battery1"],
                                                            "soc_battery2": socs["battery2"]})
    plant = Plant(pc)
    mcfg = motion or MotionSection()
    power = PowerStack(plant, sources, socs, detector=detector, stop_when_spent=stop_when_spent)
    driver = MotionDriver(mcfg, load_mission(mcfg.mission), plant, laps=None)
    res = run(plant, driver, [power], duration_s=duration_s, record_every_s=record_every_s, progress=progress)
    return DriveRun(sources, res, power)


def collapse_detector_factory(gamma: float | None = None) -> Detector:
    """Algorithm 1 over both packs with the shipped default model, exactly as the collapse_detector
    service runs it (PowerSampleDetector): PowerSample → CollapseAlarm per completed window."""
    from services.collapse_detector.detect import GAMMA, PowerSampleDetector
    from services.collapse_detector.model import load_model

    return PowerSampleDetector(load_model(None), gamma=GAMMA if gamma is None else gamma)


def configurations(duration_s: float, progress=None) -> dict[str, DriveRun]:
    return {c: drive(c, duration_s, progress=progress) for c in CONFIGURATIONS}


def full_discharge(max_hours: float = 12.0, progress=None, initial_soc: dict[str, float] | None = None) -> DriveRun:
    return drive("battery", max_hours * SECONDS_PER_HOUR, detector=collapse_detector_factory(), stop_when_spent=True,
                 initial_soc=initial_soc, record_every_s=10.0, progress=progress)


def _hours(t_s: float | None) -> float | None:
    return None if t_s is None else round(t_s / SECONDS_PER_HOUR, 3)


def experiment(duration_s: float = 1200.0, *, full: bool = True, max_hours: float = 12.0,
               initial_soc: dict[str, float] | None = None, out: Path | None = None, progress=None) -> dict:
    t0 = time.monotonic()
    runs = configurations(duration_s, progress)
    result: dict = {}
    for name, r in runs.items():
        slope = r.soc_slope_per_h()
        tot = r.result.totals
        life = lifetime_from_slope(slope)
        result[name] = {"lifetime_h": None if life is None else round(life, 3),
                        "soc_slope_per_h": round(slope, 6), "thesis_lifetime_h": THESIS_LIFETIME_H[name],
                        "distance_m": round(tot.distance_m, 1),
                        "energy_wh": {k: round(v, 3) for k, v in tot.energy_wh.items()},
                        "min_bus_v": round(tot.min_bus_v, 2)}
    discharge: DriveRun | None = None
    if full:
        discharge = full_discharge(max_hours, progress, initial_soc)
        power, tot = discharge.power, discharge.result.totals
        switch = power.switch_t_s
        result["backup_extra_h"] = _hours(tot.seconds - switch) if switch is not None else None
        result["full_discharge"] = {
            "switch_h": _hours(switch),
            "switch_soc": None if power.switch_soc is None else round(power.switch_soc, 4),
            "end_h": _hours(tot.seconds), "end_reason": discharge.result.end_reason,
            "end_soc": {p: round(s, 4) for p, s in zip(("battery1", "battery2"), discharge.result.end_soc,
                                                       strict=True)},
            "alarms": [{"t_h": _hours(t), "pack": p, "method": m} for t, p, m in power.alarms],
            "min_bus_v": round(tot.min_bus_v, 2), "distance_m": round(tot.distance_m, 1),
            "thesis_backup_extra_h": THESIS_BACKUP_EXTRA_H,
        }
    result["duration_s"] = duration_s
    result["wall_s"] = round(time.monotonic() - t0, 1)
    if out is not None:
        write_outputs(out, result, runs, discharge)
    return result


def write_outputs(out: Path, result: dict, runs: dict[str, DriveRun], discharge: DriveRun | None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in CONFIGURATIONS:
        r = result[name]
        rows.append([name, f"{-r['soc_slope_per_h'] / 60:.5f}", f"{THESIS_SLOPE_PER_MIN[name]:.4f}",
                     "∞" if r["lifetime_h"] is None else f"{r['lifetime_h']:.3f}", f"{THESIS_LIFETIME_H[name]:.3f}",
                     f"{r['energy_wh']['battery1']:.2f}", f"{r['energy_wh']['fuel_cell']:.2f}",
                     f"{r['energy_wh']['supercap']:.2f}"])
    head = ["configuration", "SOC slope /min (sim)", "Table 10 slope /min", "lifetime h (sim)",
            "Table 10 lifetime h", "battery Wh", "fuel cell Wh", "supercap Wh"]
    write_csv(out / "lifetime.csv", head, rows)
    md = [f"# Battery lifetime per source configuration (eq. 83), {result['duration_s']:.0f} s of driving each",
          "", md_table(head, rows)]
    if discharge is not None:
        fd = result["full_discharge"]
        md += ["", "## Full discharge with collapse detection and the switch to the backup", "",
               f"- switch to battery2 at {fd['switch_h']} h with battery1 at {fd['switch_soc']} true SOC; end at "
               f"{fd['end_h']} h ({fd['end_reason']}) with true SOC {fd['end_soc']}",
               f"- the backup adds {result['backup_extra_h']} h (thesis: about {THESIS_BACKUP_EXTRA_H:g} h)",
               f"- minimum bus voltage {fd['min_bus_v']} V; alarms: "
               + (", ".join(f"{a['pack']}/{a['method']} at {a['t_h']} h" for a in fd["alarms"]) or "none")]
    (out / "lifetime.md").write_text("\n".join(md) + "\n")
    (out / "lifetime.json").write_text(json.dumps(result, indent=2))
    _plots(out, runs, discharge)


def _plots(out: Path, runs: dict[str, DriveRun], discharge: DriveRun | None) -> None:
    with figure(out / "fig83_soc.png", figsize=(7, 4), title="Battery SOC per configuration (as thesis Fig. 83)") as ax:
        for name, r in runs.items():
            ax[0].plot([t / 60 for t in r.result.trace["t_s"]], r.result.trace["soc_cc_battery1"], label=name)
        style(ax[0], xlabel="time [min]", ylabel="battery SOC (Coulomb counting, eq. 82)", grid=True, legend=True)
    with figure(out / "fig84_lifetime.png", figsize=(7, 4), title="Battery lifetime (as thesis Fig. 84)") as ax:
        names = list(runs)
        sim = [lifetime_h(r.soc_slope_per_h()) for r in runs.values()]
        xs = range(len(names))
        top = 1.5 * max(THESIS_LIFETIME_H.values())  # bars beyond this are clipped and labelled
        ax[0].bar([x - 0.2 for x in xs], [min(s, top) for s in sim], 0.4, label="simulation")
        ax[0].bar([x + 0.2 for x in xs], [THESIS_LIFETIME_H[n] for n in names], 0.4, label="thesis Table 10")
        for x, s in zip(xs, sim, strict=True):
            ax[0].text(x - 0.2, min(s, top), "∞" if not math.isfinite(s) else f"{s:.3g} h", ha="center",
                       va="bottom", fontsize=8)
        ax[0].set_ylim(0, top * 1.1)
        ax[0].set_xticks(list(xs), names)
        style(ax[0], ylabel="battery lifetime [h] (eq. 83)", legend=True)
    if discharge is not None:
        with figure(out / "full_discharge.png", figsize=(7, 4),
                    title="Full discharge: primary, collapse alarm, backup") as ax:
            tr = discharge.result.trace
            t = [x / SECONDS_PER_HOUR for x in tr["t_s"]]
            for pack in ("battery1", "battery2"):
                ax[0].plot(t, tr[f"soc_{pack}"], label=f"{pack} SOC (true)")
            if discharge.power.switch_t_s is not None:
                ax[0].axvline(discharge.power.switch_t_s / SECONDS_PER_HOUR, color="k", ls="--", label="switch-over")
            style(ax[0], xlabel="time [h]", ylabel="SOC", grid=True, legend=True)
