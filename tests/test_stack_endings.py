"""`hpr up` runs that end with their reason: a fault that keeps the mission from finishing is warned about
before the start, and the run that makes no progress ends on its own with the cause in the summary."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from services.stack.summary import STALL_S, format_text
from tests.conftest import ROOT

pytestmark = pytest.mark.slow  # a whole stack (deselect with -m "not slow")

MISSION = ROOT / "tests" / "data" / "mission_short.json"


def test_permanent_gps_outage_warns_and_ends_with_its_cause(rendezvous):
    proc = subprocess.run([sys.executable, "-m", "common.cli", "up", "--sim", "--together", "--mission", str(MISSION),
                           "--fault", "gps_outage", "--rendezvous", rendezvous, "--robot", f"g{os.getpid()}",
                           "--json", "--wall-timeout", "300"], cwd=ROOT, capture_output=True, text=True, timeout=360,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 1, proc.stderr[-3000:]  # the mission did not finish
    warning = proc.stderr.splitlines()[0]
    assert warning.startswith("hpr up: warning: gps_outage from 0 s until the run ends") and "cannot finish" in warning
    d = json.loads(proc.stdout)
    assert d["stopped"] == "stalled" and not d["goal_reached"] and d["distance_m"] == 0.0
    assert d["stall"]["since_s"] < 1.0 and "gps" in d["stall"]["reason"]  # motion said why it stood
    assert d["mission_time_s"] >= STALL_S  # ended by the bound, not by the wall timeout
    text = format_text(d)
    assert "no progress for 60 s" in text
    ended = next(line for line in text.splitlines() if "the run ended" in line)
    assert "no progress along the mission since 0 s" in ended
    assert "Cause: gps_outage from 0 s until the run ends" in ended and "GPS fix" in ended
