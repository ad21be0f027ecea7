"""``hpr experiment collapse``: thesis Table 14 situations and a randomized study of VT / CT / ANN alarms.

Every discharge runs through the pack model's batch API (services/sim/battery.py) to cutoff; the
detectors see *measured* signals and are scored on the *true* SOC at their first alarm:
FA above 10 %, TA 10 … 7 %, LA below 7 % or never (thesis §4.1, models.md).

Measurement chain: services/collapse_detector/sensors.py (10-bit ADC, LEM current transducer).

Table 14 situations (the thesis's own loads are not published; these follow its description):
test 1 — a bulb switched ON/OFF: 4 A square wave, 20 s period; test 2 — continuous discharge:
3 A constant; robot — a drive-like load (profiles.drive_like) at 2.15 A mean, the current that
empties 6.6 Ah in the thesis's 3.07 h battery-only drive (Table 10), with the noisy current
measurement the thesis reports (σ 0.3 A, offset +0.3 A), which is what misleads CT.

Randomized study (none of these loads is in the training grid): drive-like (mean 1.5–8 A) and
random ON/OFF switching (2–10 A) loads; pack spread ±10 % (uniform) in capacity, resistances,
capacitances and ±1 % in E_o; voltage noise σ 5–50 mV, current noise σ 0.02–0.3 A and offset
±0.4 A; ADC quantisation as above; a true initial SOC of 85–100 % while CT assumes 100 % and the
rated 6.6 Ah.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models.battery import DEFAULT_PACK, PackParams, discharge_batch
from services.collapse_detector.detect import CT_SOC, GAMMA, VT_V, alarm_class
from services.collapse_detector.model import DEFAULT_MODEL, PACKAGE_DIR, Detector, load_model
from services.collapse_detector.profiles import TS, drive_like, random_switching
from services.collapse_detector.sensors import measure

STRIDE = 199


@dataclass
class Case:
    name: str
    kind: str  # "square", "constant", "drive", "switching"
    level_a: float
    params: PackParams
    soc0: float
    v_noise: float
    i_noise: float
    i_offset: float
    seed: int
    period_s: float = 20.0


class _Load:
    """Endless chunked current of one case (drive-like and switching loads generated segment-wise)."""

    def __init__(self, case: Case) -> None:
        self.c = case
        self.rng = np.random.default_rng(case.seed)
        self.k = 0

    def take(self, n: int) -> np.ndarray:
        c, k0 = self.c, self.k
        self.k += n
        if c.kind == "constant":
            return np.full(n, c.level_a)
        if c.kind == "square":
            t = (k0 + np.arange(n)) * TS
            return np.where((t % c.period_s) < c.period_s / 2, c.level_a, 0.0)
        if c.kind == "drive":
            return drive_like(self.rng, n, c.level_a)
        return random_switching(self.rng, n, c.level_a)


def _measure(rng: np.random.Generator, v: np.ndarray, i: np.ndarray, cases: list[Case], rows: np.ndarray):
    vn = np.array([cases[r].v_noise for r in rows])[:, None]
    inn = np.array([cases[r].i_noise for r in rows])[:, None]
    off = np.array([cases[r].i_offset for r in rows])[:, None]
    return measure(rng, v, i, vn, inn, off)


def run_cases(cases: list[Case], detectors: dict[str, Detector], gamma: float = GAMMA,
              confirm: int = 1) -> list[dict[str, Any]]:
    """Discharge every case to cutoff; first alarm of VT, CT and each detector with the true SOC there.

    ``confirm``: consecutive windows with output 1 ≥ γ needed for an ANN alarm (Algorithm 1: 1).
    """
    n = len(cases)
    loads = [_Load(c) for c in cases]
    noise_rng = np.random.default_rng([c.seed for c in cases])
    prev_v = np.zeros((n, STRIDE))
    prev_i = np.zeros((n, STRIDE))
    have = np.zeros(n, dtype=bool)
    soc_cc = np.ones(n)  # CT assumes a full pack of the rated capacity
    alarms: dict[str, np.ndarray] = {m: np.full(n, np.nan) for m in ("vt", "ct", *detectors)}
    alarm_t: dict[str, np.ndarray] = {m: np.full(n, np.nan) for m in alarms}
    cap = 3600.0 * DEFAULT_PACK.capacity_ah
    streak = {name: np.zeros(n, dtype=np.int64) for name in detectors}

    def chunks() -> Iterator[np.ndarray]:
        while True:
            yield np.stack([ld.take(STRIDE * 64) for ld in loads])

    def first_into(name: str, rows: np.ndarray, mask: np.ndarray, soc: np.ndarray, start: int) -> None:
        hit = mask.any(axis=1)
        for j in np.flatnonzero(hit):
            r = rows[j]
            if np.isnan(alarms[name][r]):
                k = int(mask[j].argmax())
                alarms[name][r] = soc[j, k]
                alarm_t[name][r] = (start + k + 1) * TS

    def on_block(rows, start, i, v, soc, n_valid):
        valid = np.arange(v.shape[1])[None, :] < n_valid[:, None]
        vm, im = _measure(noise_rng, v, i, cases, rows)
        first_into("vt", rows, (vm < VT_V) & valid, soc, start)
        cc = soc_cc[rows, None] - np.cumsum(im, axis=1) * (TS / cap)
        first_into("ct", rows, (cc <= CT_SOC) & valid, soc, start)
        soc_cc[rows] = cc[:, -1]
        ready = rows[have[rows]]
        if ready.size:
            sel = have[rows]
            wv = np.concatenate([prev_v[ready], vm[sel, :1]], axis=1)
            wi = np.concatenate([prev_i[ready], im[sel, :1]], axis=1)
            for name, det in detectors.items():
                _, out = det.window_outputs(wv, wi)
                above = out[:, 0] >= gamma
                streak[name][ready] = np.where(above, streak[name][ready] + 1, 0)
                m = (streak[name][ready] >= confirm)[:, None]
                first_into(name, ready, m, soc[sel, :1], start)
        full = n_valid == v.shape[1]
        have[rows] = full
        prev_v[rows[full]] = vm[full]
        prev_i[rows[full]] = im[full]

    res = discharge_batch(chunks(), TS, [c.params for c in cases], np.array([c.soc0 for c in cases]),
                          record=False, on_chunk=on_block, block_steps=STRIDE)
    out = []
    for r, c in enumerate(cases):
        row: dict[str, Any] = {"name": c.name, "runtime_h": float(res.end_step[r] * TS / 3600)}
        for m in alarms:
            s = None if np.isnan(alarms[m][r]) else float(alarms[m][r])
            row[m] = {"class": alarm_class(s), "soc": s,
                      "t_h": None if np.isnan(alarm_t[m][r]) else float(alarm_t[m][r] / 3600)}
        out.append(row)
    return out


def table14_cases() -> list[Case]:
    p = DEFAULT_PACK
    return [
        Case("preliminary_test1_square_load", "square", 4.0, p, 1.0, 0.01, 0.05, 0.0, 11),
        Case("preliminary_test2_continuous", "constant", 3.0, p, 1.0, 0.01, 0.05, 0.0, 12),
        Case("robot_battery_test", "drive", 2.15, p, 1.0, 0.02, 0.3, 0.3, 13),
    ]


def random_cases(runs: int, seed: int) -> list[Case]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(runs):
        spread = lambda: float(rng.uniform(0.9, 1.1))  # noqa: E731 - ±10 % pack spread
        params = PackParams(capacity_ah=6.6 * spread(), resistance_scale=spread(), capacitance_scale=spread(),
                            ocv_scale=float(rng.uniform(0.99, 1.01)))
        kind = "drive" if k % 2 == 0 else "switching"
        level = float(rng.uniform(1.5, 8.0)) if kind == "drive" else float(rng.uniform(2.0, 10.0))
        out.append(Case(f"random{k:03d}_{kind}", kind, level, params, float(rng.uniform(0.85, 1.0)),
                        float(rng.uniform(0.005, 0.05)), float(rng.uniform(0.02, 0.3)),
                        float(rng.uniform(-0.4, 0.4)), seed * 100_003 + k))
    return out


def _detectors(extra: list[Path] | None = None) -> dict[str, Detector]:
    """The shipped thesis-feature and default models, plus any ``extra`` weight files."""
    models = PACKAGE_DIR / "models"
    dets = {"ann_thesis": load_model(models / "thesis.pt"), "ann_default": load_model(DEFAULT_MODEL)}
    for path in extra or []:
        dets[f"ann_{path.stem}"] = load_model(path)
    return dets


def summarize(rows: list[dict[str, Any]], methods: list[str]) -> dict[str, dict[str, Any]]:
    out = {}
    for m in methods:
        classes = [r[m]["class"] for r in rows]
        n = len(classes)
        socs = [r[m]["soc"] for r in rows if r[m]["soc"] is not None]
        out[m] = {c: round(classes.count(c) / n, 4) for c in ("TA", "FA", "LA")} | {
            "counts": {c: classes.count(c) for c in ("TA", "FA", "LA")},
            "median_soc_at_alarm": float(np.median(socs)) if socs else None,
        }
    return out


def run_experiment(runs: int = 200, seed: int = 1, workers: int = 1, models: list[Path] | None = None,
                   gamma: float = GAMMA, confirm: int = 1) -> dict[str, Any]:
    t0 = time.perf_counter()
    dets = _detectors(models)
    methods = ["vt", "ct", *dets]
    t14 = run_cases(table14_cases(), dets, gamma, confirm)
    cases = random_cases(runs, seed)
    if workers > 1 and runs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        parts = [cases[w::workers] for w in range(workers)]
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as pool:
            res = list(pool.map(run_cases, parts, [dets] * workers, [gamma] * workers, [confirm] * workers))
        rows = [r for part in res for r in part]
        rows.sort(key=lambda r: r["name"])
    else:
        rows = run_cases(cases, dets, gamma, confirm)
    return {
        "table14": t14,
        "thesis_table14": {"preliminary_test1_square_load": {"vt": "FA soc=12%", "ct": "TA soc=10%", "ann": "TA 7.73%"},
                           "preliminary_test2_continuous": {"vt": "FA soc=17%", "ct": "TA soc=10%", "ann": "TA 10%"},
                           "robot_battery_test": {"vt": "FA t=0.39h", "ct": "LA t=1.8h", "ann": "TA t=1.668h"}},
        "random": {"runs": runs, "seed": seed, "summary": summarize(rows, methods), "rows": rows},
        "methods": methods,
        "gamma": gamma,
        "confirm": confirm,
        "models": {k: d.name for k, d in dets.items()},
        "seconds": round(time.perf_counter() - t0, 2),
    }


def print_report(rep: dict[str, Any]) -> None:
    methods = rep["methods"]
    print("Table 14 situations (true SOC at the first alarm; thesis beside):")
    print("| test | " + " | ".join(methods) + " | thesis VT / CT / ANN |")
    print("|---|" + "---|" * (len(methods) + 1))
    for r in rep["table14"]:
        th = rep["thesis_table14"].get(r["name"], {})
        cells = []
        for m in methods:
            a = r[m]
            cells.append(f"{a['class']} " + (f"soc={100 * a['soc']:.1f}% t={a['t_h']:.2f}h" if a["soc"] is not None
                                              else "no alarm"))
        print(f"| {r['name']} | " + " | ".join(cells) + f" | {th.get('vt')} / {th.get('ct')} / {th.get('ann')} |")
    s = rep["random"]["summary"]
    print(f"\nRandomized study: {rep['random']['runs']} unseen discharges (rates; counts)")
    print("| method | TA | FA | LA | median SOC at alarm |")
    print("|---|---|---|---|---|")
    for m in methods:
        x = s[m]
        med = "—" if x["median_soc_at_alarm"] is None else f"{100 * x['median_soc_at_alarm']:.1f} %"
        print(f"| {m} | {x['TA']:.3f} ({x['counts']['TA']}) | {x['FA']:.3f} ({x['counts']['FA']}) | "
              f"{x['LA']:.3f} ({x['counts']['LA']}) | {med} |")
    print(f"\n({rep['seconds']} s)")
