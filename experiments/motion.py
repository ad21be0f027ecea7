"""Deterministic motion experiments: ``hpr experiment controllers`` and ``hpr experiment kf``.

controllers (thesis §4.3, Fig. 23–42), on :func:`experiments.harness.speed_loop`:
- step 0 → 100 rad/s on the bench motor (Table 9, modified R_a = 9 Ω; Fig. 28–30) with a load-torque
  step at 2 s (disturbance rejection), and a wheel-speed step 0 → 10 rad/s on the robot motor
  (Table 13), for gpc (n_y = 10, λ = 1, the bench tuning of §4.3.3), pi_cc and pid_zn (tuned from
  the FOPDT fit of the simulated reaction curve), all limited to ±24 V with anti-wind-up;
- the NEDC (docs/models.md "NEDC") scaled so that 120 km/h is 80 % of the bench motor's speed at 24 V;
- the n_y/λ stability cases of Fig. 23–26 (closed-loop poles and responses);
- constrained GPC vs unconstrained GPC vs clipping without anti-wind-up.
Criteria: IAE = ∫|e|dt, ISE = ∫e²dt, ITAE = ∫t|e|dt (docs/models.md), 2 % settling time, overshoot,
peak armature current, electrical energy drawn ∫max(v·i, 0)dt.

kf (thesis §5.1, Fig. 47–50), on :func:`experiments.harness.run_mission` (the simulator's whole
plant under motion's controller): the mission with and without the wheel KF (and with the
adaptive-noise KF) under encoder noise: RMS and max cross-track error, armature energy.

Each writes ``results.md``, CSV files and PNG plots into the output folder and returns the JSON.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from experiments.harness import run_mission, speed_loop
from experiments.plotting import figure, reference, style, zoom_inset
from experiments.report import json_safe, metrics_csv, metrics_table, write_csv
from models.motor import MotorParams
from models.robot import CONTROL_PERIOD_S
from services.motion import baselines, gpc, mission
from services.motion.config import MotionSection
from services.motion.controller import baseline_gains, design_params, gpc_gains

DT = CONTROL_PERIOD_S  # controller period Δ (docs/models.md "Robot")
V_BUS = 24.0  # nominal bus for the comparisons (MegaMoto supply; packs ≈ 22–25 V, docs/models.md)
CONTROLLERS = ("gpc", "pi_cc", "pid_zn")

# docs/models.md "NEDC": (time s, speed km/h); ECE-15 run 4 times then EUDC.
ECE15 = [(0, 0), (11, 0), (15, 15), (23, 15), (25, 10), (28, 0), (49, 0), (54, 15), (56, 15), (61, 32), (85, 32),
         (93, 10), (96, 0), (117, 0), (122, 15), (124, 15), (133, 35), (135, 35), (143, 50), (155, 50), (163, 35),
         (176, 35), (178, 35), (185, 10), (188, 0), (195, 0)]
EUDC = [(0, 0), (20, 0), (25, 15), (27, 15), (36, 35), (38, 35), (46, 50), (48, 50), (61, 70), (111, 70), (119, 50),
        (188, 50), (201, 70), (251, 70), (286, 100), (316, 100), (336, 120), (346, 120), (362, 80), (370, 50),
        (380, 0), (400, 0)]


def nedc_points() -> tuple[np.ndarray, np.ndarray]:
    """The NEDC as breakpoints (t [s], v [km/h]), 1180 s."""
    ts: list[float] = []
    vs: list[float] = []
    for rep in range(4):
        for t, v in ECE15[(1 if rep else 0):]:
            ts.append(rep * 195 + t)
            vs.append(v)
    for t, v in EUDC[1:]:
        ts.append(4 * 195 + t)
        vs.append(v)
    return np.array(ts, float), np.array(vs, float)


def nedc_speed(t: np.ndarray) -> np.ndarray:
    ts, vs = nedc_points()
    return np.interp(t, ts, vs)


# ------------------------------------------------------------------------------------- controllers
def make_controller(name: str, params: MotorParams, u_max: float, n_y: int = 10, lam: float = 1.0,
                    n_u: int | None = None):
    if name == "gpc":
        return gpc.Gpc(gpc_gains(params, DT, n_y, lam, n_u), u_max)
    return baselines.Pid(baseline_gains(params, DT, "pi-cc" if name == "pi_cc" else "pid-zn"), DT, u_max)


class ClipOnlyGpc(gpc.Gpc):
    """GPC clipped at the output but remembering the *computed* increments (wind-up), for comparison."""

    __slots__ = ("_u_internal", "_clip")

    def __init__(self, gains: gpc.GpcGains, u_max: float) -> None:
        super().__init__(gains, math.inf)
        self._u_internal = 0.0
        self._clip = u_max

    def step(self, r: float, y: float, u_max: float | None = None) -> float:
        self.u = self._u_internal
        u = super().step(r, y)  # unconstrained law, memory = computed Δu
        self._u_internal = u
        return min(max(u, -self._clip), self._clip)


def criteria(run: dict[str, np.ndarray], window: slice | None = None, step: bool = True) -> dict[str, float]:
    t, r, y = run["t"], run["r"], run["y"]
    e = r - y
    out = {"iae": float(np.sum(np.abs(e)) * DT), "ise": float(np.sum(e * e) * DT),
           "itae": float(np.sum(t * np.abs(e)) * DT),
           "peak_current_a": float(np.max(np.abs(run["i"]))),
           "energy_j": float(np.sum(np.clip(run["p"], 0.0, None)) * DT),
           "peak_voltage_v": float(np.max(np.abs(run["u"]))),
           "effort_tv_v": float(np.sum(np.abs(np.diff(run["u"]))))}  # total variation Σ|Δu|
    if step:
        w = window or slice(0, t.size)
        tw, yw, rf = t[w], y[w], float(r[w][-1])
        outside = np.nonzero(np.abs(yw - rf) > 0.02 * abs(rf))[0]
        out["settling_s"] = float(tw[outside[-1] + 1] - tw[0]) if outside.size and outside[-1] + 1 < tw.size \
            else (0.0 if not outside.size else math.inf)
        out["overshoot_pct"] = float(max(0.0, (np.max(yw) - rf) / abs(rf) * 100.0))
    return out


def _runs_csv(path: Path, t: np.ndarray, ref: np.ndarray, runs: dict[str, dict[str, np.ndarray]],
              rows: slice = slice(None)) -> None:
    """Speed, voltage and current of each run beside the reference."""
    write_csv(path, ["t_s", "ref"] + [f"{c}_{k}" for c in runs for k in ("w", "v", "i")],
              zip(*([t[rows], ref[rows]] + [runs[c][k][rows] for c in runs for k in ("y", "u", "i")]), strict=True))


def _plot_runs(path: Path, ref: np.ndarray, runs: dict[str, dict[str, np.ndarray]], panels: list[tuple[str, str]],
               title: str, figsize: tuple[float, float], ref_lw: float | None = None,
               limit_v: float | None = None) -> None:
    """One panel per (signal, label) of ``panels``, every run on each; the reference on the first;
    ``limit_v``: the ±limit drawn on the voltage panel."""
    t = next(iter(runs.values()))["t"]
    with figure(path, len(panels), figsize=figsize, sharex=True, title=title) as ax:
        reference(ax[0], t, ref, **({} if ref_lw is None else {"lw": ref_lw}))
        for c, r in runs.items():
            for a_, (key, _label) in zip(ax, panels, strict=True):
                a_.plot(r["t"], r[key], label=c)
        for a_, (key, label) in zip(ax, panels, strict=True):
            if key == "u" and limit_v is not None:
                a_.axhline(limit_v, color="grey", lw=0.8)
                a_.axhline(-limit_v, color="grey", lw=0.8)
            style(a_, ylabel=label)
        style(ax[0], legend=True)
        style(ax[-1], xlabel="t [s]")


def controllers(out_dir: str | Path) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bench, robot = MotorParams.bench(), MotorParams.robot()
    res: dict = {}

    # 1. Bench step 0 → 100 rad/s, load-torque step at 2 s (Fig. 28-30).
    n = 400
    ref = np.full(n, 100.0)
    load = np.where(np.arange(n) * DT >= 2.0, 0.01, 0.0)  # 0.01 N·m ≈ 14 rad/s open-loop droop
    runs = {c: speed_loop(bench, make_controller(c, bench, V_BUS), ref, load) for c in CONTROLLERS}
    res["step"] = {c: criteria(r, slice(0, 200)) for c, r in runs.items()}
    for c, r in runs.items():
        res["step"][c]["disturbance_iae"] = float(np.sum(np.abs(r["r"][200:] - r["y"][200:])) * DT)
    _runs_csv(out / "step_bench.csv", runs["gpc"]["t"], ref, runs)
    _plot_runs(out / "step_bench.png", ref, runs, [("y", "ω [rad/s]"), ("u", "v_a [V]"), ("i", "i_a [A]")],
               "Bench motor step 0→100 rad/s, ±24 V, 0.01 N·m load step at 2 s (cf. thesis Fig. 28–30)", (8, 8))

    # 2. Robot wheel step 0 → 10 rad/s on both wheels: the driving mode of the coupled drive train, i.e.
    # eq. 11–12 with J + m·r²/2 (models.motor.mode_params, as the plant). Controllers designed as motion
    # designs them (on that driving mode, GPC with the [motion.gpc] defaults; the baselines' rules fed the
    # driving mode's reaction curve); for comparison the Table 13 design (n_y 10, λ 1) on the same plant,
    # and on the motor alone (the model before the body's inertia).
    n = 600
    ref_r = np.full(n, 10.0)
    on_robot = design_params(MotionSection())[0]
    gcfg = MotionSection().gpc
    robot_ctrl = {c: (make_controller(c, on_robot, V_BUS, gcfg.n_y, gcfg.lam, gcfg.n_u) if c == "gpc"
                      else make_controller(c, on_robot, V_BUS)) for c in CONTROLLERS}
    runs_r = {c: speed_loop(on_robot, robot_ctrl[c], ref_r) for c in CONTROLLERS}
    runs_t = {c: speed_loop(on_robot, make_controller(c, robot, V_BUS), ref_r) for c in CONTROLLERS}
    runs_m = {c: speed_loop(robot, make_controller(c, robot, V_BUS), ref_r) for c in CONTROLLERS}
    res["step_robot"] = {c: criteria(r) for c, r in runs_r.items()}
    res["step_robot_table13_design"] = {c: criteria(r) for c, r in runs_t.items()}
    res["step_robot_motor_only"] = {c: criteria(r) for c, r in runs_m.items()}
    res["tuning_robot"] = {"gpc": {"n_y": gcfg.n_y, "n_u": gcfg.n_u, "lambda": gcfg.lam},
                           "pi_cc": baseline_gains(on_robot, DT, "pi-cc").as_dict(),
                           "pid_zn": baseline_gains(on_robot, DT, "pid-zn").as_dict()}
    res["robot_wheel_inertia_kgm2"] = on_robot.J_eq
    _runs_csv(out / "step_robot.csv", runs_r["gpc"]["t"], ref_r, runs_r)
    _plot_runs(out / "step_robot.png", ref_r, runs_r, [("y", "wheel ω [rad/s]"), ("u", "v_a [V]"), ("i", "i_a [A]")],
               f"Robot wheel step 0→10 rad/s, Table 13 motor + body (J = {on_robot.J_eq:.4f} kg·m²), ±24 V",
               (8, 8), limit_v=V_BUS)

    # 3. NEDC scaled to the bench motor (Fig. 36-42).
    w_max = 0.8 * V_BUS * bench.dc_gain()
    t = np.arange(int(1180 / DT)) * DT
    ref_n = nedc_speed(t) / 120.0 * w_max
    runs_n = {c: speed_loop(bench, make_controller(c, bench, V_BUS), ref_n, preview=c == "gpc") for c in CONTROLLERS}
    runs_n["gpc_no_preview"] = speed_loop(bench, make_controller("gpc", bench, V_BUS), ref_n)
    res["nedc"] = {c: criteria(r, step=False) for c, r in runs_n.items()}
    res["nedc_scale_rad_s_at_120_kmh"] = w_max
    _runs_csv(out / "nedc.csv", t, ref_n, runs_n, slice(None, None, 10))
    with figure(out / "nedc.png", 3, figsize=(10, 9),
                title=f"NEDC scaled to the bench motor (120 km/h → {w_max:.0f} rad/s), cf. thesis Fig. 36–42") as ax:
        reference(ax[0], t, ref_n, label="NEDC reference")
        zoom = slice(int(140 / DT), int(170 / DT))
        for c in CONTROLLERS:
            r = runs_n[c]
            ax[0].plot(r["t"], r["y"], lw=0.8, label=c)
            ax[1].plot(r["t"], np.cumsum(np.abs(r["r"] - r["y"])) * DT, label=f"{c} IAE")
        for c in reversed(CONTROLLERS):  # gpc drawn last, on top
            ax[2].plot(runs_n[c]["t"][zoom], runs_n[c]["i"][zoom], lw=0.7, label=c, color=f"C{CONTROLLERS.index(c)}")
        def _nedc_zoom(ins) -> None:
            reference(ins, t[zoom], ref_n[zoom], label=None)
            for c in CONTROLLERS:
                ins.plot(runs_n[c]["t"][zoom], runs_n[c]["y"][zoom], lw=0.9, color=f"C{CONTROLLERS.index(c)}")

        zoom_inset(ax[0], 140.0, 170.0, _nedc_zoom, bounds=(0.22, 0.5, 0.36, 0.46))
        style(ax[0], ylabel="ω [rad/s]", legend=True, loc="upper left")
        style(ax[1], ylabel="∫|e|dt [rad]", legend=True)
        style(ax[2], ylabel="i_a [A] (140–170 s)", xlabel="t [s]", legend=True)

    # 4. Stability cases of Fig. 23-26 on the bench motor (unconstrained, as the thesis).
    a, b = gpc.plant_from_tustin(*bench.tustin_tf(DT))
    n = 300
    ref_s = np.full(n, 100.0)
    stab = {}
    cases_s = [(50, 1000.0), (10, 1000.0), (50, 1.0), (10, 1.0)]
    runs_s = {}
    for ny, lam in cases_s:
        g = gpc.design(a, b, ny, lam)
        rho = float(np.max(np.abs(gpc.closed_loop_poles(a, b, g))))
        r = speed_loop(bench, gpc.Gpc(g), ref_s)
        m = criteria(r)
        name = f"n_y={ny}, λ={lam:g}"
        runs_s[name] = (r, rho)
        stab[name] = {"n_y": ny, "lambda": lam, "spectral_radius": rho, "stable": rho < 1.0,
                      "final_rad_s": float(r["y"][-1]), "settling_s": m["settling_s"], "iae": m["iae"],
                      "peak_voltage_v": m["peak_voltage_v"]}
    # one panel per λ (the two horizons of λ = 1 differ by < 1 % and would hide each other on one axis),
    # distinct line styles, and the first 0.4 s of λ = 1 magnified
    styles = {10: {"ls": "-", "lw": 1.6},
              50: {"ls": "--", "lw": 1.4, "marker": "o", "markevery": 6, "ms": 3.5, "mfc": "none"}}
    with figure(out / "stability.png", 1, 2, figsize=(11, 4.2), sharex=False,
                suptitle="GPC n_y / λ cases of thesis Fig. 23–26 (bench motor, unconstrained)") as ax:
        t_s = np.arange(n) * DT
        for a_, lam in zip(ax, (1000.0, 1.0), strict=True):
            reference(a_, t_s, ref_s)
            for k, (ny, lm) in enumerate(cases_s):
                if lm != lam:
                    continue
                r, rho = runs_s[f"n_y={ny}, λ={lm:g}"]
                a_.plot(r["t"], r["y"], color=f"C{k}", label=f"n_y={ny} (ρ={rho:.4f})", **styles[ny])
            style(a_, xlabel="t [s]", ylabel="ω [rad/s]", title=f"λ = {lam:g}", legend=True, loc="lower right")

        def _zoom(ins) -> None:
            reference(ins, t_s, ref_s, label=None)
            for k, (ny, lm) in enumerate(cases_s):
                if lm == 1.0:
                    r, _ = runs_s[f"n_y={ny}, λ={lm:g}"]
                    ins.plot(r["t"], r["y"], color=f"C{k}", **styles[ny])

        zoom_inset(ax[1], 0.0, 0.4, _zoom, bounds=(0.45, 0.3, 0.5, 0.4))
    res["stability"] = stab

    # 5. Constrained vs unconstrained vs clipping with wind-up (a 0→200→100 rad/s profile).
    n = 400
    ref_c = np.where(np.arange(n) * DT < 2.0, 200.0, 100.0)
    g = gpc_gains(bench, DT, 10, 1.0)
    cases = {"constrained (anti-wind-up)": gpc.Gpc(g, V_BUS), "unconstrained": gpc.Gpc(g),
             "clipped, memory winds up": ClipOnlyGpc(g, V_BUS)}
    runs_c = {k: speed_loop(bench, c, ref_c) for k, c in cases.items()}
    res["constraint"] = {k: {**criteria(r, step=False), "settling_after_drop_s": criteria(
        {kk: vv[200:] for kk, vv in r.items()} | {"t": r["t"][200:]}, step=True)["settling_s"]}
        for k, r in runs_c.items()}
    _plot_runs(out / "constraint.png", ref_c, runs_c, [("y", "ω [rad/s]"), ("u", "v_a [V]")],
               "GPC (n_y=10, λ=1) with the ±24 V bus limit, bench motor", (8, 6), ref_lw=1.0, limit_v=V_BUS)

    res["tuning"] = {"pi_cc": baseline_gains(bench, DT, "pi-cc").as_dict(),
                     "pid_zn": baseline_gains(bench, DT, "pid-zn").as_dict(),
                     "gpc": {"n_y": 10, "lambda": 1.0, "tustin_num": list(bench.tustin_tf(DT)[0]),
                             "tustin_den": list(bench.tustin_tf(DT)[1])}}
    best = {k: min(CONTROLLERS, key=lambda c, k=k: res["step"][c][k]) for k in ("iae", "ise", "itae")}
    best_nedc = {k: min(CONTROLLERS, key=lambda c, k=k: res["nedc"][c][k]) for k in ("iae", "ise", "itae")}
    res["best"] = {"step": best, "nedc": best_nedc}
    metrics_csv(out / "metrics.csv", {"step_bench": res["step"], "step_robot": res["step_robot"],
                                      "step_robot_motor_only": res["step_robot_motor_only"],
                                      "nedc": res["nedc"], "constraint": res["constraint"]})
    keys = ["iae", "ise", "itae", "settling_s", "overshoot_pct", "peak_current_a", "energy_j", "peak_voltage_v",
            "effort_tv_v"]
    md = ["# Controller comparison (thesis §4.3)", "",
          "Bench motor: thesis Table 9 with modified R_a = 9 Ω; robot motor: Table 13. Δ = 0.01 s, ±24 V limit.",
          "GPC n_y = 10, λ = 1 (thesis §4.3.3) on the Tustin model; PI Cohen–Coon and PID Ziegler–Nichols from",
          "the FOPDT fit of the simulated reaction curve (+Δ/2 hold delay). Settling/overshoot over the first 2 s.",
          "Controllers see an encoder speed (4096 counts/rev over Δ); errors are on the true speed;",
          "effort_tv_v = Σ|Δu| (the voltage activity the thesis's Fig. 42 shows as current ripple).",
          "", "## Step 0 → 100 rad/s, bench motor (load step 0.01 N·m at 2 s)", "",
          metrics_table(res["step"], keys + ["disturbance_iae"]), "",
          "## Step 0 → 10 rad/s, robot wheel (Table 13 motor + the body's inertia, both wheels)", "",
          f"Wheel inertia J + m·r²/2 = {on_robot.J_eq:.4f} kg·m² (models.motor.mode_params); controllers",
          f"designed on it, as the motion service designs them (GPC n_y {gcfg.n_y}, n_u {gcfg.n_u}, λ {gcfg.lam:g};",
          "PI/PID rules on its reaction curve). 6 s shown; settling over the whole run.", "",
          metrics_table(res["step_robot"], keys), "",
          "Same plant, controllers designed on Table 13 alone (GPC n_y 10, λ 1; the design before):", "",
          metrics_table(res["step_robot_table13_design"], keys), "",
          "Same step on the motor alone (J_eq = 0.0031 kg·m², the model before the body's inertia):", "",
          metrics_table(res["step_robot_motor_only"], keys), "",
          f"## NEDC (120 km/h → {w_max:.0f} rad/s), bench motor", "",
          "gpc sees the known cycle n_y samples ahead (r→ of eq. 42); gpc_no_preview holds r over the horizon.", "",
          metrics_table(res["nedc"], ["iae", "ise", "itae", "peak_current_a", "energy_j", "peak_voltage_v",
                                      "effort_tv_v"]), "",
          f"Lowest error — step: {best}; NEDC: {best_nedc}. The thesis found GPC best on all three.", "",
          "## GPC stability cases (thesis Fig. 23–26), unconstrained", "",
          metrics_table(stab, ["spectral_radius", "stable", "final_rad_s", "settling_s", "iae", "peak_voltage_v"]),
          "", "## Constrained vs unconstrained GPC (0 → 200 → 100 rad/s)", "",
          metrics_table(res["constraint"], ["iae", "ise", "peak_voltage_v", "peak_current_a", "energy_j",
                                            "settling_after_drop_s"]), ""]
    (out / "results.md").write_text("\n".join(md))
    return json_safe(res)


# -------------------------------------------------------------------------------------------- kf
KF_COLUMNS = {"t_s": "t_s", "x_m": "x_m", "y_m": "y_m", "ref_x_m": "ref_x", "ref_y_m": "ref_y",
              "cross_track_m": "cross_track", "right_ref": "right_ref", "right_meas": "right_meas",
              "right_est": "right_est", "right_true": "right_true", "left_v": "left_v", "right_v": "right_v"}


def kf(out_dir: str | Path, noise_rad_s: float = 1.0, seed: int = 1, mission_file: str | None = None) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = mission.load(mission_file)
    variants: dict[str, Callable[[], MotionSection]] = {
        "without_kf": lambda: MotionSection.model_validate({"kalman": {"enabled": False}}),
        "with_kf": lambda: MotionSection(),
        "adaptive_kf": lambda: MotionSection.model_validate({"kalman": {"adaptive": True}}),
    }
    runs = {k: run_mission(f(), m, encoder_noise_rad_s=noise_rad_s, seed=seed) for k, f in variants.items()}
    res: dict = {"noise_rad_s": noise_rad_s, "seed": seed, "mission": m.name}
    for k, r in runs.items():
        ct = r.column("cross_track")
        tot = r.totals
        speed_err = r.column("right_est") - r.column("right_true")
        res[k] = {"rms_cross_track_m": float(np.sqrt(np.mean(ct ** 2))), "max_cross_track_m": float(ct.max()),
                  "energy_j": tot.motor_drawn_j, "energy_wh": tot.motor_drawn_j / 3600.0, "regen_j": tot.motor_regen_j,
                  "peak_current_a": tot.peak_motor_a, "duration_s": tot.seconds, "goal_reached": r.end_reason == "done",
                  "speed_rms_error_rad_s": float(np.sqrt(np.mean(speed_err ** 2)))}
        write_csv(out / f"{k}.csv", list(KF_COLUMNS), zip(*(r.trace[c] for c in KF_COLUMNS.values()), strict=True))
    names = list(variants)
    with figure(out / "paths.png", 1, 3, figsize=(16, 4.6),
                suptitle=f"Mission {m.name!r}, encoder noise σ = {noise_rad_s} rad/s (cf. thesis Fig. 49–50)") as ax:
        for a_, k in zip(ax, names, strict=True):
            r = runs[k]
            reference(a_, m.waypoints[:, 0], m.waypoints[:, 1], label="reference path")
            a_.plot(r.trace["x_m"], r.trace["y_m"], lw=1, color="C0", label="robot")
            a_.plot(r.trace["x_m"][0], r.trace["y_m"][0], "o", color="C2", label="start")
            a_.set_aspect("equal")
            style(a_, xlabel="E [m]", ylabel="N [m]", legend=True, loc="center",
                  title=f"{k.replace('_', ' ')}: RMS {res[k]['rms_cross_track_m']:.3f} m, max "
                        f"{res[k]['max_cross_track_m']:.3f} m")
    with figure(out / "wheel_speed.png", 4, figsize=(10, 10), sharex=True, height_ratios=(1, 1, 1, 0.8),
                suptitle="Right wheel speed, first 30 s (cf. thesis Fig. 47–48)") as ax:
        for a_, k in zip(ax[:3], names, strict=True):
            tr = runs[k].trace
            sl = slice(0, min(len(tr["t_s"]), 300))
            reference(a_, tr["t_s"][sl], tr["right_ref"][sl])
            a_.plot(tr["t_s"][sl], tr["right_meas"][sl], lw=0.6, color="C7", label="measured")
            if k != "without_kf":
                a_.plot(tr["t_s"][sl], tr["right_est"][sl], lw=1.1, color="C1", label="KF estimate")
            style(a_, ylabel="ω_R [rad/s]", title=k.replace("_", " "), legend=True, loc="lower right", ncol=3)
        for j, k in enumerate(names):
            tr = runs[k].trace
            sl = slice(0, min(len(tr["t_s"]), 300))
            err = np.asarray(tr["right_est"][sl]) - np.asarray(tr["right_true"][sl])
            ax[3].plot(tr["t_s"][sl], err, lw=0.8, color=f"C{j}",
                       label=f"{k.replace('_', ' ')} (RMS {res[k]['speed_rms_error_rad_s']:.2f})")
        style(ax[3], xlabel="t [s]", ylabel="speed used − true [rad/s]", legend=True, loc="lower right", ncol=3)
    keys = ["rms_cross_track_m", "max_cross_track_m", "energy_wh", "regen_j", "peak_current_a", "duration_s",
            "goal_reached", "speed_rms_error_rad_s"]
    rows = {k: res[k] for k in variants}
    md = ["# KF effect on GPC path following (thesis §5.1)", "",
          f"Mission {m.name!r} ({m.speed_m_s} m/s) on the simulator's whole plant (battery only; robot motors,",
          "Table 13; body load torques; the MIDG's Gauss–Markov GPS error at 10 Hz), encoder 4096 counts/rev plus",
          f"Gaussian speed noise σ = {noise_rad_s} rad/s, GPC per mode ([motion] defaults), seed {seed}.",
          "Energy: drawn by the",
          "two armatures (regenerated energy apart).", "",
          metrics_table(rows, keys, first="variant"), ""]
    (out / "results.md").write_text("\n".join(md))
    metrics_csv(out / "metrics.csv", {"kf": rows})
    return json_safe(res)
