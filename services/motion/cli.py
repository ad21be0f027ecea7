"""``hpr motor identify``, ``hpr experiment controllers``, ``hpr experiment kf`` (import-light)."""

from __future__ import annotations

import argparse
import json


def cmd_identify(args: argparse.Namespace) -> int:
    from services.motion import identify

    try:
        res = identify.identify(args.no_load, args.locked_rotor, args.spin_down, args.step)
    except identify.IdentifyError as exc:
        from common.runner import fail

        return fail("hpr motor identify", exc)
    if args.json:
        print(json.dumps(res))
        return 0
    names = {"K_b": "V·s/rad (eq. 15)", "K_t": "N·m/A (= K_b, §2.3.1)", "R_a": "Ω (eq. 16, measured e_a)",
             "B_m": "N·m·s/rad (eq. 18)", "L_a": "H (eq. 17)", "J_eq": "kg·m² (eq. 19)",
             "R_a_from_setpoint_v": "Ω (eq. 16 on the PWM set-point voltage)",
             "R_a_affine_fit": "Ω (slope of e_a on i_a with an intercept)",
             "B_m_affine_fit": "N·m·s/rad (eq. 77 slope with an intercept)",
             "omega_per_amp_intercept": "rad/s (intercept of that fit)"}
    for k, v in res.items():
        print(f"{k:24s} {v:.6g}  {names.get(k, '')}")
    return 0


def cmd_controllers(args: argparse.Namespace) -> int:
    from services.motion import experiments

    res = experiments.controllers(args.out)
    print(json.dumps(res) if args.json else experiments.summary_text(res))
    return 0


def cmd_kf(args: argparse.Namespace) -> int:
    from services.motion import experiments

    res = experiments.kf(args.out, noise_rad_s=args.noise, seed=args.seed, mission_file=args.mission)
    print(json.dumps(res) if args.json else experiments.summary_text(res))
    return 0


def register(registry) -> None:
    p = registry.subcommand("motor", "identify", "PMDC parameters from no-load / locked-rotor recordings "
                            "(thesis §2.3)", cmd_identify)
    p.add_argument("--no-load", required=True, metavar="FILE.csv", help="columns e_a_V, omega_ss_rad_s, i_a_A")
    p.add_argument("--locked-rotor", required=True, metavar="FILE.csv", help="columns v_a_V, e_a_V, i_a_A")
    p.add_argument("--spin-down", metavar="FILE.csv", help="columns t_s, omega_rad_s (gives J_eq)")
    p.add_argument("--step", metavar="FILE.csv", help="locked-rotor voltage step: t_s, v_a_V, i_a_A (gives L_a)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = registry.experiment("controllers", "GPC vs PI (Cohen-Coon) vs PID (Ziegler-Nichols): step and NEDC "
                            "(thesis Fig. 23-42)", cmd_controllers)
    p.add_argument("--out", default="out/controllers", help="output folder (Markdown, CSV, PNG)")
    p.add_argument("--json", action="store_true")
    p = registry.experiment("kf", "default mission with and without the wheel Kalman filter under encoder noise "
                            "(thesis Fig. 49-50)", cmd_kf)
    p.add_argument("--out", default="out/kf", help="output folder (Markdown, CSV, PNG)")
    p.add_argument("--noise", type=float, default=1.0, help="encoder speed noise σ, rad/s (default 1.0)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--mission", help="mission JSON (default: the package's default mission)")
    p.add_argument("--json", action="store_true")
