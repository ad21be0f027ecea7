"""``hpr report``: figures named after the thesis's, headline figures against the generator's exact truth."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from matplotlib import image as mpimg

from common.bus import encode
from common.cli import main as hpr
from common.messages import PACKS, SOURCES
from services.recorder.mcapfile import BusMcapWriter
from services.recorder.report import ReportError, make_report
from tests.recorder_mission import Truth, mission


def record(path, truth: Truth, **kw) -> None:
    w = BusMcapWriter(path)
    base = time.time_ns()
    for key, msg in mission(truth=truth, **kw):
        w.write(key, encode(msg), "application/json;" + type(msg).__name__, base + msg.stamp)
    w.close()


@pytest.fixture(scope="module")
def mission_report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    truth = Truth()
    record(d / "run.mcap", truth, duration_s=40.0)
    assert hpr(["report", str(d / "run.mcap"), "--out", str(d / "out")]) == 0
    return d, truth, json.loads((d / "out" / "summary.json").read_text())


def test_figures_named_after_the_thesis_and_not_blank(mission_report):
    d, _truth, _s = mission_report
    names = sorted(p.name for p in (d / "out").glob("*.png"))
    assert names == ["fig51_lla_path.png", "fig52_path.png", "fig53_54_wheel_speeds.png", "fig77_82_sources.png",
                     "fig83_soc.png", "fig87_90_ann.png"]
    for name in names:
        img = mpimg.imread(d / "out" / name)
        assert img.shape[0] > 300 and img.shape[1] > 500
        assert float(np.std(img[..., :3])) > 0.05, f"{name} looks blank"
    md = (d / "out" / "summary.md").read_text()
    for name in names:
        assert f"({name})" in md


def test_headline_figures_match_the_generator(mission_report):
    _d, truth, s = mission_report
    assert s["configuration"] == "battery+sc+fc"
    assert s["duration_s"] == pytest.approx(truth.duration_s, abs=0.011)
    assert s["distance_m"] == pytest.approx(truth.distance_m, rel=1e-3)
    assert s["odometry_path_m"] == pytest.approx(truth.distance_m, rel=0.02)
    assert s["cross_track_rms_m"] == pytest.approx(truth.cross_track_rms_m, rel=1e-3)
    assert s["cross_track_max_m"] == pytest.approx(0.05, abs=1e-3)
    for src in SOURCES:
        assert s["energy_wh"][src] == pytest.approx(truth.energy_wh[src], rel=0.01, abs=2e-4), src
        assert s["charge_ah"][src] == pytest.approx(truth.charge_ah[src], rel=0.01, abs=1e-5), src
    # energy balance of the passive-parallel bus: what the sources deliver is what the load takes
    assert sum(s["energy_wh"].values()) == pytest.approx(s["load_energy_wh"], rel=2e-3)
    for p in PACKS:
        assert s["soc"][p]["start"] == pytest.approx(truth.soc_start[p], abs=1e-6)
        assert s["soc"][p]["end"] == pytest.approx(truth.soc_end[p], abs=5e-5)
    # the primary's SOC change is the charge it delivered over its 6.6 Ah capacity (eq. 82)
    assert -s["soc"]["battery1"]["change"] == pytest.approx(truth.charge_ah["battery1"] / 6.6, rel=0.02)
    assert truth.switch_over_s is not None
    (t_switch, text), = s["switch_overs"]
    assert t_switch == pytest.approx(truth.switch_over_s, abs=0.011) and "battery2" in text
    assert s["alarms"]["battery1"]["ann_s"] == pytest.approx(t_switch, abs=0.011)
    assert s["alarms"]["battery2"]["ann_s"] is None
    assert s["lifetime_h"] > 0


def test_battery_only_run_and_truncated_file(tmp_path):
    truth = Truth()
    record(tmp_path / "b.mcap", truth, duration_s=4.0, configuration="battery", soc1=0.9)
    data = (tmp_path / "b.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) - 2000])  # no summary/footer
    res = make_report(tmp_path / "cut.mcap", tmp_path / "cut")
    figs = {p.name for p in res.figures}
    assert "fig55_56_sources.png" in figs and "fig87_90_ann.png" in figs
    assert res.summary["energy_wh"]["supercap"] == 0.0 and res.summary["energy_wh"]["fuel_cell"] == 0.0
    assert res.summary["energy_wh"]["battery1"] == pytest.approx(truth.energy_wh["battery1"], rel=0.05)
    assert res.summary["switch_overs"] == [] and res.summary["alarms"]["battery1"]["ann_s"] is None
    assert res.complete is False and "cut short" in res.summary_path.read_text()


def test_bad_inputs_one_line_errors(tmp_path, capsys):
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    assert hpr(["report", str(tmp_path / "x.mcap"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"hpr report: error: {tmp_path / 'x.mcap'}: not an MCAP file (bad magic)"
    assert hpr(["record", "recover", str(tmp_path / "x.mcap")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.tmp")) and not (tmp_path / "x-recovered.mcap").exists()
    assert hpr(["report", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    w = BusMcapWriter(tmp_path / "empty.mcap")
    w.close()
    with pytest.raises(ReportError, match="no hpr/<robot>"):
        make_report(tmp_path / "empty.mcap", tmp_path / "o")
