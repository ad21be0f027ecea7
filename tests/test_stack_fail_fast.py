"""`hpr up` fails fast and clearly: every bad input is one line and exit 2 before anything starts; a
service that refuses its configuration or crash-loops stops the stack; a signal stops it non-zero;
the temporary run folder goes with it.

Each case drives the real `hpr up` (real processes, real Zenoh on loopback) and waits for it to exit
with a deadline: the process must have ended by then (how long it took is benchmarks/fail_fast.py's).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from services.collapse_detector.model import DEFAULT_MODEL
from tests.conftest import ROOT, wait_until

DEADLINE_S = 10.0  # the bound for an input error; measured ≈ 1–2 s on the shared 2-core VM
MISSION = ROOT / "tests" / "data" / "mission_short.json"


def hpr_up(rendezvous: str, tmp: Path, *args: str, sim: bool = True) -> subprocess.Popen:
    """`hpr up` with its temporary folders in ``tmp`` (so the test sees what it leaves behind)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", TMPDIR=str(tmp))
    argv = [sys.executable, "-m", "common.cli", "up", *(["--sim"] if sim else []), "--quiet",
            "--rendezvous", rendezvous, "--robot", f"f{os.getpid()}", *args]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def finish(proc: subprocess.Popen, deadline_s: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=deadline_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"hpr up still running after {deadline_s:.0f} s; stderr: {err[-2000:]}")
    return proc.returncode, out, err


def run_dirs(tmp: Path) -> list[Path]:
    return sorted(tmp.glob("hpr-up-*"))


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture
def tmp(tmp_path: Path) -> Path:
    d = tmp_path / "tmp"
    d.mkdir()
    return d


def robot_toml(tmp_path: Path, gps: Path, arduino: Path) -> Path:
    """A robot TOML whose secure Zenoh config is there (checked first) and whose devices may not be."""
    zconf = write(tmp_path / "robot.json5", "{}")
    return write(tmp_path / "robot.toml", f'[bus]\nzenoh_config = "{zconf}"\n\n[gps]\nport = "{gps}"\n\n'
                                          f'[io_bridge]\nport = "{arduino}"\n')


CASES = {
    "missing mission": (["--mission", "{tmp_path}/nope.json"], "{tmp_path}/nope.json: no such mission file"),
    "unknown mission field": (["--mission", "{tmp_path}/colour.json"],
                              "{tmp_path}/colour.json: unknown field(s) colour"),
    "bad mission value": (["--mission", "{tmp_path}/fast.json"], "speed_m_s must be in (0, 5], got 50.0"),
    "bogus fault": (["--fault", "bogus:start=1"], "fault 'bogus:start=1': unknown kind 'bogus' (one of pack_fade"),
    "fault argument": (["--fault", "gps_outage:start=-3"], "gps_outage:start=-3"),
    "initial-soc pack": (["--initial-soc", "battery3=0.5"], "--initial-soc 'battery3=0.5': expected battery1=SOC"),
    "initial-soc format": (["--initial-soc", "battery1"], "--initial-soc 'battery1': expected battery1=SOC"),
    "initial-soc range": (["--initial-soc", "battery2=1.5"], "--initial-soc 'battery2=1.5': SOC must be in [0, 1]"),
    "controller": (["--controller", "lqr"], "argument --controller: invalid choice: 'lqr'"),
    "sources": (["--sources", "battery+sc+fc+nuclear"], "argument --sources: invalid choice"),
    "missing config": (["--config", "{tmp_path}/none.toml"], "{tmp_path}/none.toml: no such file"),
    "unknown config field": (["--config", "{tmp_path}/typo.toml"], "motion.contoller"),
    "not a model": (["--config", "{tmp_path}/model.toml"],
                    "model: {tmp_path}/garbage.pt: not a collapse model (not a torch.save archive)"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_exit_2_before_anything_starts(case, rendezvous, tmp_path, tmp):
    write(tmp_path / "colour.json", json.dumps({"waypoints": [[0, 0], [5, 0]], "colour": "red"}))
    write(tmp_path / "fast.json", json.dumps({"waypoints": [[0, 0], [5, 0]], "speed_m_s": 50}))
    write(tmp_path / "typo.toml", '[motion]\ncontoller = "gpc"\n')
    write(tmp_path / "garbage.pt", "not a torch file")
    write(tmp_path / "garbage.json", "{}")
    write(tmp_path / "model.toml", f'[collapse_detector]\nmodel = "{tmp_path}/garbage.pt"\n')
    args, message = CASES[case]
    proc = hpr_up(rendezvous, tmp, *(a.format(tmp_path=tmp_path) for a in args))
    code, out, err = finish(proc, DEADLINE_S)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("hpr up: error: ") and message.format(tmp_path=tmp_path) in lines[0], lines[0]
    assert out == "" and run_dirs(tmp) == []  # nothing started, and no run folder left behind


def test_robot_mode_without_the_devices_is_one_line(rendezvous, tmp_path, tmp):
    midg, arduino = tmp_path / "hpr-midg", tmp_path / "hpr-arduino"
    proc = hpr_up(rendezvous, tmp, "--config", str(robot_toml(tmp_path, midg, arduino)), sim=False)
    code, _out, err = finish(proc, DEADLINE_S)
    assert code == 2 and err.strip().splitlines() == [
        f"hpr up: error: [gps] port {midg}: no such device (plugged in? deploy/99-hpr.rules names it)"]
    midg.write_bytes(b"")  # the MIDG is there now, the Arduino still is not
    proc = hpr_up(rendezvous, tmp, "--config", str(robot_toml(tmp_path, midg, arduino)), sim=False)
    code, _out, err = finish(proc, DEADLINE_S)
    assert code == 2 and err.strip().splitlines() == [
        f"hpr up: error: [io_bridge] port {arduino}: no such device (plugged in? deploy/99-hpr.rules names it)"]
    assert run_dirs(tmp) == []


@pytest.mark.slow  # the detector imports torch first: 8–40 s on the shared 2-core VM
def test_a_service_refusing_its_configuration_stops_the_stack_without_restart(rendezvous, tmp_path, tmp):
    """A model that passes every check short of loading it (a zip archive beside valid metadata) but whose
    weights are not a network: only the detector, once torch is imported, can tell."""
    model = tmp_path / "broken.pt"
    with zipfile.ZipFile(model, "w") as z:
        z.writestr("broken/data.pkl", b"not a pickle")
    shutil.copy(DEFAULT_MODEL.with_suffix(".json"), tmp_path / "broken.json")
    config = write(tmp_path / "robot.toml", f'[collapse_detector]\nmodel = "{model}"\n')
    proc = hpr_up(rendezvous, tmp, "--config", str(config), "--mission", str(MISSION))
    code, out, err = finish(proc, 60.0)  # the detector imports torch before it can refuse: a few seconds
    lines = err.strip().splitlines()
    assert code == 2, err
    assert lines[-1] == ("hpr up: error: collapse_detector exited with 2 (a configuration error: not restarted); "
                         "stack stopped (--keep keeps its log and the run folder)")
    assert "hpr up: last lines of collapse_detector's log:" in lines
    assert any(line.startswith("  collapse_detector| ") and f"{model}: not a collapse model" in line for line in lines)
    assert "restarting" not in err and out == ""
    assert run_dirs(tmp) == []


def pids_of(robot: str, service: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", f"common.cli run {service} --robot {robot} "], capture_output=True,
                         text=True).stdout
    return [int(x) for x in out.split()]


def test_a_crash_loop_gives_up_after_max_restarts(rendezvous, tmp_path, tmp):
    """motion killed (SIGKILL) each time it comes back: after --max-restarts 1 the stack gives up."""
    proc = hpr_up(rendezvous, tmp, "--mission", str(MISSION), "--max-restarts", "1", "--keep")
    robot = f"f{os.getpid()}"
    killed: set[int] = set()
    try:
        for _ in range(2):  # the first start and the one restart
            assert wait_until(lambda: bool(set(pids_of(robot, "motion")) - killed) or proc.poll() is not None, 60)
            for pid in set(pids_of(robot, "motion")) - killed:
                os.kill(pid, signal.SIGKILL)
                killed.add(pid)
        code, _out, err = finish(proc, DEADLINE_S + 5.0)  # the back-off (0.5 s), then the stop (≤ 5 s)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = err.strip().splitlines()
    assert code == 1, err
    # (a logging handler installed by a library may prefix the line with a time and level)
    assert any(ln.endswith("motion exited with SIGKILL; restarting in 0.5 s") for ln in lines), err
    assert lines[-1].startswith("hpr up: error: motion exited with SIGKILL after 1 restart(s) in a row: crash loop, "
                                "given up; stack stopped (its log: "), lines[-1]
    kept = run_dirs(tmp)
    assert len(kept) == 1 and (kept[0] / "logs" / "motion.log").is_file()  # --keep
    assert not pids_of(robot, "sim") and not pids_of(robot, "power_manager"), "children left behind"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_stack_and_exits_non_zero(sig, rendezvous, tmp):
    proc = hpr_up(rendezvous, tmp, "--mission", str(MISSION), "--json")
    robot = f"f{os.getpid()}"
    try:
        assert wait_until(lambda: bool(pids_of(robot, "motion")) or proc.poll() is not None, 60), "nothing started"
        assert proc.poll() is None
        assert len(run_dirs(tmp)) == 1
        proc.send_signal(sig)
        code, out, err = finish(proc, DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 128 + sig, err
    assert err.strip().splitlines()[-1] == f"hpr up: stopped by {signal.Signals(sig).name}"
    summary = json.loads(out.strip().splitlines()[-1])  # what ran until then is still summarised
    assert summary["signal"] == signal.Signals(sig).name and summary["run_dir"] is None
    assert run_dirs(tmp) == []  # the temporary run folder is removed
    assert not pids_of(robot, "sim") and not pids_of(robot, "motion"), "children left behind"


def test_a_signal_while_setting_up_still_exits_non_zero(rendezvous, tmp):
    """SIGTERM before any service runs (during the checks and the credentials): 143, folder removed."""
    proc = hpr_up(rendezvous, tmp, "--mission", str(MISSION))
    assert wait_until(lambda: bool(run_dirs(tmp)) or proc.poll() is not None, 30)
    proc.send_signal(signal.SIGTERM)
    code, _out, err = finish(proc, DEADLINE_S)
    assert code == 143, err
    assert err.strip().splitlines()[-1] == "hpr up: stopped by SIGTERM"
    assert run_dirs(tmp) == []
