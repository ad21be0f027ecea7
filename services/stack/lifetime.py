"""`hpr experiment lifetime`: thesis §5.2.5 and Table 10, plus the backup pack's extra hours.

1. Each source configuration drives the same mission (the default loop, lap after lap) for the same
   simulated time; the Coulomb-counted SOC of the active pack is fitted by a straight line and
   extrapolated to SOC 0 by eq. 83 (SOC_1 = 1, SOC_2 = 0, T_1 = 0), beside Table 10.
2. One full discharge, battery only (as the thesis's robot battery test, §5.3.1): the collapse
   detector watches the primary, the power manager switches to the backup make-before-break, and the
   drive goes on until the backup is spent too; the hours after the switch are what the backup adds
   (thesis abstract: about 3 h).
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

from services.stack.closedloop import RunResult, lifetime_h, run

CONFIGURATIONS = ("battery", "battery+sc", "battery+fc", "battery+sc+fc")
# Thesis Table 10 (tests/data/reference/thesis-table10-lifetime.csv): lifetime in hours. Its slopes are
# per minute (1/0.0054/60 = 3.09 h), although the CSV column says per hour.
THESIS_LIFETIME_H = {"battery": 3.069, "battery+sc": 3.1885, "battery+fc": 12.804, "battery+sc+fc": 16.65}
THESIS_SLOPE_PER_MIN = {"battery": 0.0054, "battery+sc": 0.0052, "battery+fc": 0.0011, "battery+sc+fc": 0.001}
THESIS_BACKUP_EXTRA_H = 3.0  # abstract: "the backup battery adds about 3 h"


def collapse_detector_factory(gamma: float | None = None):
    """Algorithm 1 over both packs with the shipped default model, exactly as the collapse_detector
    service runs it (PowerSampleDetector): PowerSample → CollapseAlarm per completed window."""
    from services.collapse_detector.detect import GAMMA, PowerSampleDetector
    from services.collapse_detector.model import load_model

    return PowerSampleDetector(load_model(None), gamma=GAMMA if gamma is None else gamma).on_power


def configurations(duration_s: float, progress=None) -> dict[str, RunResult]:
    return {c: run(c, duration_s, progress=progress) for c in CONFIGURATIONS}


def full_discharge(max_hours: float = 12.0, progress=None, initial_soc: dict[str, float] | None = None) -> RunResult:
    return run("battery", max_hours * 3600.0, detector=collapse_detector_factory(), stop_when_all_collapsed=True,
               initial_soc=initial_soc, record_every_s=10.0, progress=progress)


def experiment(duration_s: float = 1200.0, *, full: bool = True, max_hours: float = 12.0,
               initial_soc: dict[str, float] | None = None, out: Path | None = None, progress=None) -> dict:
    t0 = time.monotonic()
    runs = configurations(duration_s, progress)
    result: dict = {}
    for name, r in runs.items():
        slope = r.soc_slope_per_h()
        result[name] = {"lifetime_h": round(lifetime_h(slope), 3) if slope < 0 else None,
                        "soc_slope_per_h": round(slope, 6), "thesis_lifetime_h": THESIS_LIFETIME_H[name],
                        "distance_m": round(r.distance_m, 1), "energy_wh": {k: round(v, 3) for k, v in
                                                                             r.energy_wh.items()},
                        "min_bus_v": round(r.min_bus_v, 2)}
    discharge: RunResult | None = None
    if full:
        discharge = full_discharge(max_hours, progress, initial_soc)
        switch = discharge.switch_t_s
        result["backup_extra_h"] = round((discharge.duration_s - switch) / 3600.0, 3) if switch is not None else None
        result["full_discharge"] = {
            "switch_h": round(switch / 3600.0, 3) if switch is not None else None,
            "end_h": round(discharge.duration_s / 3600.0, 3), "end_reason": discharge.end_reason,
            "alarms": [{"t_h": round(t / 3600.0, 3), "pack": p, "method": m} for t, p, m in discharge.alarms],
            "min_bus_v": round(discharge.min_bus_v, 2), "distance_m": round(discharge.distance_m, 1),
            "thesis_backup_extra_h": THESIS_BACKUP_EXTRA_H,
        }
    result["duration_s"] = duration_s
    result["wall_s"] = round(time.monotonic() - t0, 1)
    if out is not None:
        write_outputs(out, result, runs, discharge)
    return result


def write_outputs(out: Path, result: dict, runs: dict[str, RunResult], discharge: RunResult | None) -> None:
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
    with open(out / "lifetime.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(rows)
    md = [f"# Battery lifetime per source configuration (eq. 83), {result['duration_s']:.0f} s of driving each",
          "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    if discharge is not None:
        fd = result["full_discharge"]
        md += ["", "## Full discharge with collapse detection and the switch to the backup", "",
               f"- switch to battery2 at {fd['switch_h']} h; end at {fd['end_h']} h ({fd['end_reason']})",
               f"- the backup adds {result['backup_extra_h']} h (thesis: about {THESIS_BACKUP_EXTRA_H:g} h)",
               f"- minimum bus voltage {fd['min_bus_v']} V; alarms: "
               + (", ".join(f"{a['pack']}/{a['method']} at {a['t_h']} h" for a in fd["alarms"]) or "none")]
    (out / "lifetime.md").write_text("\n".join(md) + "\n")
    (out / "lifetime.json").write_text(json.dumps(result, indent=2))
    _plots(out, runs, discharge)


def _plots(out: Path, runs: dict[str, RunResult], discharge: RunResult | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in runs.items():
        ax.plot([t / 60 for t in r.trace.t_s], r.trace.soc_cc["battery1"], label=name)
    ax.set_xlabel("time [min]")
    ax.set_ylabel("battery SOC (Coulomb counting, eq. 82)")
    ax.set_title("Battery SOC per configuration (as thesis Fig. 83)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig83_soc.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    names = list(runs)
    sim = [lifetime_h(r.soc_slope_per_h()) for r in runs.values()]
    xs = range(len(names))
    top = 1.5 * max(THESIS_LIFETIME_H.values())  # bars beyond this are clipped and labelled
    ax.bar([x - 0.2 for x in xs], [min(s, top) for s in sim], 0.4, label="simulation")
    ax.bar([x + 0.2 for x in xs], [THESIS_LIFETIME_H[n] for n in names], 0.4, label="thesis Table 10")
    for x, s in zip(xs, sim, strict=True):
        ax.text(x - 0.2, min(s, top), "∞" if not math.isfinite(s) else f"{s:.3g} h", ha="center", va="bottom",
                fontsize=8)
    ax.set_ylim(0, top * 1.1)
    ax.set_xticks(list(xs), names)
    ax.set_ylabel("battery lifetime [h] (eq. 83)")
    ax.set_title("Battery lifetime (as thesis Fig. 84)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig84_lifetime.png", dpi=110)
    plt.close(fig)
    if discharge is not None:
        fig, ax = plt.subplots(figsize=(7, 4))
        t = [x / 3600 for x in discharge.trace.t_s]
        for pack in ("battery1", "battery2"):
            ax.plot(t, discharge.trace.soc_true[pack], label=f"{pack} SOC (true)")
        if discharge.switch_t_s is not None:
            ax.axvline(discharge.switch_t_s / 3600, color="k", ls="--", label="switch-over")
        ax.set_xlabel("time [h]")
        ax.set_ylabel("SOC")
        ax.set_title("Full discharge: primary, collapse alarm, backup")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "full_discharge.png", dpi=110)
        plt.close(fig)
