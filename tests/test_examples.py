"""The example inputs in examples/ are what their README lines and docs say they are."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from models.battery import CUTOFF_V
from services.collapse_detector.traces import read_csv
from services.gps import midg
from services.motion import mission as missionmod
from tests.conftest import REFERENCE, ROOT

EXAMPLES = ROOT / "examples"


def test_missions_parse_and_the_lla_one_is_the_enu_box_scaled():
    box = missionmod.load(EXAMPLES / "mission.json")
    assert box.waypoints.tolist() == [[0, 0], [8, 0], [8, 4], [0, 4], [0, 0]] and box.laps == 1
    lla = missionmod.load(EXAMPLES / "mission-lla.json")
    # the lat/lon corners were computed for a 12 m × 6 m box about the origin (eq. 70–73): back to ENU within 1 mm
    assert np.allclose(lla.waypoints, [[0, 0], [12, 0], [12, 6], [0, 6], [0, 0]], atol=1e-3) and lla.laps == 2


def test_midg_capture_is_a_clean_mbin_stream_of_the_box_mission():
    data = (EXAMPLES / "midg-capture.bin").read_bytes()
    assert len(data) < 300_000
    reader = midg.MidgReader()
    frames = reader.feed(data)
    assert reader.stats.rejected == 0 and reader.stats.bytes_skipped == 0
    names = {f.name for f in frames}
    assert {"NAV_PV", "NAV_SENSOR", "GPS_PV", "STATUS"} <= names
    from common.geodesy import DEFAULT_ORIGIN

    enu = []
    for f in frames:
        msg = midg.decode(f)
        if isinstance(msg, midg.NavPv):
            lon, lat, alt = msg.pos.x, msg.pos.y, msg.pos.z  # LLA wire order: X = longitude
            enu.append(DEFAULT_ORIGIN.lla_to_enu(lat, lon, alt)[:2])
    e, n = np.array(enu).T
    # 10 Hz for the 40 s mission; the track stays on the 8 m × 4 m box (GPS error σ 0.3 m, docs/sim.md)
    assert 350 <= len(enu) <= 500
    assert -1.5 < e.min() and e.max() < 9.5 and -1.5 < n.min() and n.max() < 5.5
    assert e.max() > 7.0 and n.max() > 3.0  # it went round


def test_discharge_trace_is_100_hz_through_the_knee_to_cutoff():
    t, v, i = read_csv(EXAMPLES / "discharge.csv.gz")  # the collapse detector's own reader
    assert np.allclose(np.diff(t), 0.01, atol=1e-6)
    assert 120.0 < t[-1] < 1800.0  # minutes, not hours
    assert v[0] > 21.0 and v[-20:].mean() < CUTOFF_V + 0.3  # from above the knee down to the 18 V cutoff
    assert 1.5 < i.mean() < 4.0  # the default loop's ≈ 2.2–2.5 A (README)


def test_motor_tables_are_the_thesis_tables():
    assert (EXAMPLES / "motor" / "no-load.csv").read_bytes() == (REFERENCE / "thesis-table11-no-load.csv").read_bytes()
    assert (EXAMPLES / "motor" / "locked-rotor.csv").read_bytes() == \
        (REFERENCE / "thesis-table12-locked-rotor.csv").read_bytes()


def test_the_robot_toml_cites_only_files_in_the_repository():
    text = (ROOT / "deploy" / "robot.toml").read_text()
    cited = set(re.findall(r"\b((?:docs|services|models|common|deploy|experiments)/[\w./-]+\.\w+)", text))
    assert cited, "expected citations"
    missing = sorted(c for c in cited if not (ROOT / c).exists())
    assert missing == [], missing


def test_generator_is_the_documented_one():
    src = Path(EXAMPLES / "generate.py").read_text()
    assert "send_midg" in src and "CaptureFile" in src  # the emulator's own encoding, not a copy
