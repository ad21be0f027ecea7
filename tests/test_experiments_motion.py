"""The experiments run end to end through the CLI and say physically sensible things."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common import cli
from experiments import motion
from models.motor import MotorParams
from services.motion import gpc


def test_nedc_profile_matches_models_md():
    t, v = motion.nedc_points()
    assert t[-1] == 1180.0
    dist_km = np.trapezoid(v / 3.6, t) / 1000.0
    assert dist_km == pytest.approx(11.03, abs=0.01)  # docs/models.md: "integrating these points gives ≈ 11.03 km"


@pytest.mark.slow
def test_controllers_experiment(tmp_path, capsys):
    assert cli.main(["experiment", "controllers", "--out", str(tmp_path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for part in ("step", "nedc"):
        assert {"gpc", "pi_cc", "pid_zn"} <= set(res[part])
        for m in res[part].values():
            assert {"iae", "ise", "itae", "peak_current_a", "energy_j"} <= set(m)
    assert {"settling_s", "overshoot_pct"} <= set(res["step"]["gpc"])
    for f in ("results.md", "metrics.csv", "step_bench.csv", "nedc.csv", "step_bench.png", "nedc.png",
              "stability.png", "constraint.png", "step_robot.png"):
        assert (tmp_path / f).stat().st_size > 100, f
    # Stability table agrees with the closed-loop poles computed independently here.
    a, b = gpc.plant_from_tustin(*MotorParams.bench().tustin_tf(0.01))
    for case in res["stability"].values():
        rho = max(abs(gpc.closed_loop_poles(a, b, gpc.design(a, b, case["n_y"], case["lambda"]))))
        assert case["spectral_radius"] == pytest.approx(rho)
        assert case["final_rad_s"] == pytest.approx(100.0, abs=1.0)
    c = res["constraint"]
    assert c["unconstrained"]["peak_voltage_v"] > 24.0 >= c["constrained (anti-wind-up)"]["peak_voltage_v"]
    assert c["clipped, memory winds up"]["iae"] > c["constrained (anti-wind-up)"]["iae"]
    # Every controller reaches the bench step within the 24 V limit.
    for m in res["step"].values():
        assert m["peak_voltage_v"] <= 24.0 + 1e-9 and m["settling_s"] < 2.0


@pytest.mark.slow
def test_kf_experiment_deterministic_and_kf_helps(tmp_path, capsys):
    line = tmp_path / "line.json"
    line.write_text(json.dumps({"name": "line", "waypoints": [[0, 0], [15, 0], [15, 5]], "speed_m_s": 0.6}))
    outs = []
    for run in ("a", "b"):
        assert cli.main(["experiment", "kf", "--out", str(tmp_path / run), "--mission", str(line), "--noise", "2.0",
                         "--json"]) == 0
        outs.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    assert outs[0] == outs[1]
    res = outs[0]
    # The wheel loops are designed on the 22 kg body (docs/sim.md "Speed loop redesign"): their gain on the
    # newest speed sample turns 2 rad/s of raw encoder noise into ±24 V chatter, so without the KF the robot
    # no longer reaches the goal in the allotted time; with it, it does (the KF is what eq. 81 relies on).
    assert res["with_kf"]["goal_reached"]
    if res["without_kf"]["goal_reached"]:
        assert res["with_kf"]["rms_cross_track_m"] < res["without_kf"]["rms_cross_track_m"]
    assert res["with_kf"]["energy_j"] < res["without_kf"]["energy_j"]
    assert res["with_kf"]["speed_rms_error_rad_s"] < 0.7 * res["without_kf"]["speed_rms_error_rad_s"]
    for f in ("results.md", "metrics.csv", "with_kf.csv", "without_kf.csv", "paths.png", "wheel_speed.png"):
        assert (tmp_path / "a" / f).stat().st_size > 100, f
