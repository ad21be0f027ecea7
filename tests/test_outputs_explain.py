"""Outputs a newcomer reads alone: each figure labelled, each method named, each verdict in the thesis's
bands, every step said (pure functions and one-shot commands; no bus)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from common import messages as m
from common.formatting import lifetime
from services.collapse_detector import explain
from services.collapse_detector.detect import TraceResult, coulomb_soc
from services.power_manager.cli import _show_status
from services.recorder.mcapfile import BusMcapWriter
from services.recorder.replay import ReplayOptions, progress_text, recorded_span_s, replay
from services.stack.deploy import Install, next_steps
from services.stack.summary import STALL_S, MissionSummary, format_text
from services.stack.summary import progress_text as up_progress
from tests.conftest import ROOT
from tests.examples import SOURCE_STATE, examples


def _result(ann: int | None, vt: int | None, ct: int | None, kf: int | None, t: np.ndarray) -> TraceResult:
    def at(ix: int | None) -> float | None:
        return None if ix is None else float(t[ix])

    return TraceResult(at(ann), ann, 0.9 if ann is not None else 0.05, at(vt), vt, at(ct), ct, np.zeros((1, 2)),
                       np.zeros(1, dtype=int), at(kf), kf)


def test_collapse_detect_names_each_method_and_gives_soc_and_verdict():
    t = np.arange(1000) * 0.01
    soc = np.linspace(0.15, 0.05, 1000)  # the truth: 10 % at sample 500, 7 % at sample 800
    text = explain.text("x.csv", _result(600, 10, 500, None, t), t, soc, True, 0.15, 0.2)
    lines = text.splitlines()
    assert lines[0] == "x.csv: 1000 samples, 10.0 s, true SOC from its soc column"
    assert lines[1].startswith("  ANN    Algorithm 1: FFT + neural network") and "γ = 0.2" in lines[1]
    assert lines[2].strip() == f"alarm at 6.00 s, SOC {100 * soc[600]:.1f} %: a true alarm, in the 10–7 % band"
    assert "VT     baseline: terminal voltage < 22 V" in lines[3] and "a false alarm, above 10 %" in lines[4]
    assert "CT     baseline: Coulomb-counted SOC ≤ 10 %" in lines[5]
    assert "KF     extended Kalman filter" in lines[7]
    assert lines[8].strip() == "no alarm: late (no alarm counts as late)"


def test_collapse_detect_without_truth_says_the_soc_is_an_estimate():
    t = np.arange(1000) * 0.01
    i = np.full(1000, 3600.0 * 6.6 / 10.0)  # 1/10 of the capacity per second: −10 % SOC a second
    soc = coulomb_soc(t, i, 1.0, 6.6)
    assert np.isclose(soc[99], 1.0 - 0.1 * 1.0)  # after 100 samples (1 s)
    text = explain.text("r.mcap", _result(None, None, None, None, t), t, soc, False, 1.0, 0.2)
    assert "no true SOC in the file: SOC Coulomb-counted from --initial-soc 1" in text
    assert "no alarm (output 1 peaked at 0.050 < γ)" in text


def test_collapse_detect_missing_file_is_exit_2_with_the_commands_prefix(tmp_path):
    res = subprocess.run([sys.executable, "-m", "common.cli", "collapse", "detect", str(tmp_path / "nope.csv.gz")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 2
    assert res.stderr.startswith("hpr collapse detect: error: ") and "nope.csv.gz" in res.stderr


def test_deploy_next_steps_copy_units_to_systemd_and_enable_the_target():
    inst = Install(venv=Path("/opt/hpr/.venv"))
    steps = next_steps(Path("/tmp/units"), inst, [Path("/tmp/units/hpr.target")])
    assert steps[0].startswith("install -m 0644 /tmp/units/hpr.target /etc/systemd/system/")
    assert any("enable --now hpr.target" in s for s in steps)
    assert steps.index(steps[0]) < next(k for k, s in enumerate(steps) if "enable --now" in s)
    assert not any("/etc/systemd/system/ " in s for s in next_steps(Path("/etc/systemd/system"), inst))


def test_replay_progress_counts_recorded_time(tmp_path):
    path = tmp_path / "r.mcap"
    w = BusMcapWriter(path, fsync=False)
    stamps = [k * 500_000_000 for k in range(7)]  # 0 … 3 s of recorded time
    clock = next(x for x in examples() if isinstance(x, m.Clock))
    for k, stamp in enumerate(stamps):
        w.write("hpr/r1/sim/clock", clock.model_copy(update={"stamp": stamp, "seq": k}).model_dump_json().encode(),
                "application/json;Clock", 10**18 + stamp)
    w.close()
    assert recorded_span_s(path) == 3.0
    seen: list[str] = []
    replay(path, ReplayOptions(rate=None), lambda *_: None,
           progress=lambda st, t: seen.append(progress_text(st, t, 3.0)), progress_period_s=0.0)
    assert seen[-1] == "replaying: recorded time     3.0 s of 3.0 s | 7 messages | pass 1"


def test_up_progress_line_is_labelled():
    line = up_progress(12.34, {"battery1": 0.95, "battery2": None}, 3.14, 30.2)
    assert line == "mission time    12.3 s | SOC battery 1 95.0 % | distance    3.1 m |  30.2× real time"


def test_lifetime_reads_the_same_in_power_status_and_the_summary(capsys):
    assert lifetime(100000.0) == lifetime(1000.0) == "> 1000 h (the packs are barely used)"
    assert lifetime(2.914) == "2.91 h" and lifetime(None) == "–"
    st = {"configuration": "battery", "active_pack": "battery1", "bus_v": 24.0, "lifetime_h": 100000.0,
          "hydrogen_used_g": 0.0}
    st.update({s: {**SOURCE_STATE.model_dump(), "soc": None} for s in m.SOURCES})
    _show_status({"state": st, "status": {"phase": "idle"}, "state_file": "x"})
    assert "lifetime > 1000 h (the packs are barely used)" in capsys.readouterr().out
    s = MissionSummary()
    s.on_power_state(next(x for x in examples() if isinstance(x, m.PowerState)).model_copy(
        update={"lifetime_h": 100000.0}))
    assert "> 1000 h (the packs are barely used)" in format_text(s.as_dict(real_time_factor=1.0, restarts={}))


def test_a_pack_behind_an_open_relay_carries_none_of_the_current():
    ps = next(x for x in examples() if isinstance(x, m.PowerState))
    closed = SOURCE_STATE.model_copy(update={"connected": True})
    opened = SOURCE_STATE.model_copy(update={"connected": False})
    s = MissionSummary()
    s.on_power_state(ps.model_copy(update={"stamp": 0, "battery1": closed, "battery2": opened,
                                           "supercap": opened, "fuel_cell": opened}))
    for k in range(1000):  # 10 s at 100 Hz: battery 1 carries 2 A, battery 2's sensor reads 0.15 A of noise
        r = {src: m.SourceReading(voltage=24.0, current={"battery1": 2.0, "battery2": 0.15}.get(src, 0.0))
             for src in m.SOURCES}
        s.on_power_sample(m.PowerSample(stamp=k * 10_000_000, seq=k, bus_v=24.0, load_a=2.0, **r))
    (run,) = s.as_dict(real_time_factor=1.0, restarts={})["carriers"]
    assert run["source"] == "battery1" and run["share_pct"]["battery1"] == 100.0 and run["share_pct"]["battery2"] == 0.0


def test_no_progress_is_measured_from_the_last_step_forward():
    ms = next(x for x in examples() if isinstance(x, m.MotionState))
    s = MissionSummary()
    for k in range(5):
        s.on_motion(ms.model_copy(update={"stamp": k * 10**9, "progress": 0.1 * min(k, 2), "goal_reached": False,
                                          "mode": "stale", "stale_reason": "no gps/enu for 2.00 s"}))
    assert s.stalled_s() == 2.0  # progress last moved at 2 s
    assert s.stall() == {"since_s": 2.0, "mode": "stale", "reason": "no gps/enu for 2.00 s", "progress": 0.2}
    d = {**s.as_dict(real_time_factor=1.0, restarts={}), "stopped": "stalled", "stall": s.stall(),
         "faults": ["gps_outage:start=1"]}
    text = format_text(d)
    assert f"no progress for {STALL_S:.0f} s" in text
    assert "the run ended: no progress along the mission since 2 s (20.0 % done; motion stale: no gps/enu" in text
    assert ("Cause: gps_outage from 1 s until the run ends: GPS outage (no fix) — motion drives only with a GPS fix"
            in text)
