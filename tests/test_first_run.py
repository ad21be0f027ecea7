"""`make run`'s scenario through `hpr up`: the energy split, the collapse alarm and the make-before-break
switch to the backup, each explained by the summary; the energy split against the recorded source powers."""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

from common import messages as m
from services.motion import mission as missions
from services.recorder.mcapfile import iter_recording
from services.stack.laps import mission_seconds
from services.stack.summary import format_text
from tests.conftest import ROOT

# the whole stack for 420 s of mission time (≈ 1 min at 8x, 2 min on a busy host)
pytestmark = [pytest.mark.slow, pytest.mark.long]


def first_run_flags() -> list[str]:
    """The flags `make run` passes to `hpr up` (the Makefile's FIRST_RUN), so this test runs what users run."""
    text = (ROOT / "Makefile").read_text()
    mt = re.search(r"^FIRST_RUN\s*:=\s*(.+)$", text, re.M)
    assert mt, "Makefile: no FIRST_RUN"
    return shlex.split(mt.group(1))


def recorded_energy_wh(path, robot: str, until_s: float) -> dict[str, float]:
    """∫ V·I dt of each source over the recorded io/power samples (trapezoidal), the first ``until_s`` s."""
    rows = []
    for _s, channel, msg in iter_recording(path):
        if channel.topic == f"hpr/{robot}/io/power":
            p = m.PowerSample.model_validate_json(msg.data)
            rows.append((p.stamp, *(getattr(p, s).voltage * getattr(p, s).current for s in m.SOURCES)))
    a = np.asarray(sorted(rows), dtype=float)
    t = (a[:, 0] - a[0, 0]) * 1e-9
    keep = t <= until_s
    t, a = t[keep], a[keep]
    return {s: float(np.trapezoid(a[:, 1 + k], t)) / 3600.0 for k, s in enumerate(m.SOURCES)}


def test_make_run_shows_the_energy_split_the_alarm_and_the_switch(rendezvous, tmp_path):
    flags = first_run_flags()
    assert "--sim" in flags and "--duration" in flags
    robot = f"f{os.getpid()}"
    rec = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-m", "common.cli", "up", *flags, "--rendezvous", rendezvous,
                           "--robot", robot, "--json", "--quiet", "--record", str(rec), "--wall-timeout", "600"],
                          cwd=ROOT, capture_output=True, text=True, timeout=700,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    d = json.loads(proc.stdout.strip().splitlines()[-1])
    duration = float(flags[flags.index("--duration") + 1])
    assert d["stopped"] == "duration" and d["mission_time_s"] >= duration
    loop = missions.load(None)  # the default mission: --duration longer than it repeats it
    times = math.ceil(duration / mission_seconds(loop))
    assert times >= 2 and f"drives it {times} times" in proc.stderr
    lap_m = mission_seconds(loop) * loop.speed_m_s
    assert d["distance_m"] > 0.95 * duration * loop.speed_m_s > lap_m  # kept driving after the first lap
    # the alarm: the ANN on the primary, in the thesis's true-alarm band (SOC 10 % down to 7 %)
    ann = [a for a in d["alarms"] if a["method"] == "ann"]
    assert [a["pack"] for a in ann] == ["battery1"]
    assert 0.07 <= ann[0]["soc"] <= 0.10
    # the switch: one, to the backup, make-before-break: the bus never fell below the pack cutoff (18 V)
    assert len(d["switchovers"]) == 1
    sw = d["switchovers"][0]
    assert (sw["from"], sw["to"]) == ("battery1", "battery2") and sw["t_s"] >= ann[0]["t_s"]
    assert sw["bus_min_v"] > 18.0 and sw["bus_after_v"] > sw["bus_min_v"]
    assert d["min_bus_v"] > 18.0 and d["brownout_s"] == 0.0
    # who carried the load, in order: the fuel cell, then the primary, then the backup
    order = [c["source"] for c in d["carriers"] if c["to_s"] - c["from_s"] >= 5.0]
    assert order[-2:] == ["battery1", "battery2"] and "fuel_cell" in order[:-2]
    # the energy split adds up: per source, what the power manager accounted equals ∫ V·I of the recorded
    # samples; the shares add to 100 %
    rec_wh = recorded_energy_wh(rec, robot, d["mission_time_s"])
    for s in m.SOURCES:
        assert d["energy_wh"][s] == pytest.approx(rec_wh[s], rel=0.02, abs=0.01), s
    for s in ("battery1", "battery2", "fuel_cell"):
        assert d["energy_wh"][s] > 0.1, s
    assert sum(d["energy_share_pct"].values()) == pytest.approx(100.0, abs=0.2)
    # and the summary says so in words
    text = format_text(d)
    assert "the collapse detector's ANN saw battery 1's terminal voltage start to collapse" in text
    assert "switched from battery 1 to battery 2 make-before-break" in text
    assert "Energy delivered to the bus: battery 1" in text and "the fuel cell" in text
    assert "Lifetime estimate" in text
