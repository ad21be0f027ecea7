"""``hpr report``'s motion figures: the artists a reader needs are there (start marker, GPS outage,
cross-track panel, the reference beneath the measured speeds, zoom and error panels)."""

from __future__ import annotations

import time

import matplotlib.pyplot as plt
import numpy as np
import pytest

from common.bus import encode
from common.plotting import REFERENCE_Z
from services.recorder import report
from services.recorder.mcapfile import BusMcapWriter
from tests.recorder_mission import Truth, mission

OUTAGE = (10.0, 14.0)  # gps/enu dropped from the recording over this interval


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("figs") / "run.mcap"
    w = BusMcapWriter(path)
    base = time.time_ns()
    for key, msg in mission(truth=Truth(), duration_s=20.0):
        if key.endswith("/gps/enu") and OUTAGE[0] * 1e9 <= msg.stamp <= OUTAGE[1] * 1e9:
            continue
        w.write(key, encode(msg), "application/json;" + type(msg).__name__, base + msg.stamp)
    w.close()
    return report.load(path)


@pytest.fixture(scope="module")
def alarmed(tmp_path_factory):
    """40 s: long enough for battery 1's ANN alarm and the switch to battery 2 (tests/recorder_mission.py)."""
    path = tmp_path_factory.mktemp("figs40") / "run.mcap"
    w = BusMcapWriter(path)
    base = time.time_ns()
    for key, msg in mission(truth=Truth(), duration_s=40.0):
        w.write(key, encode(msg), "application/json;" + type(msg).__name__, base + msg.stamp)
    w.close()
    return report.load(path)


@pytest.fixture
def keep_figures(monkeypatch):
    """Leave the figures open after saving so their artists can be inspected."""
    monkeypatch.setattr(plt, "close", lambda *a, **k: None)
    yield
    monkeypatch.undo()
    plt.close("all")


def _legend(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_path_figure_has_start_outage_and_cross_track_panel(data, tmp_path, keep_figures):
    assert report.plot_path(data, tmp_path) == tmp_path / "fig52_path.png"
    fig = plt.gcf()
    path_ax, ct_ax = fig.axes
    labels = _legend(path_ax)
    assert {"reference", "odometry / KF", "GPS ENU", "start", "end", "GPS outage start"} <= set(labels)
    lines = {ln.get_label(): ln for ln in path_ax.get_lines()}
    # the GPS dots lie beneath the odometry path and the reference
    assert lines["GPS ENU"].get_zorder() < lines["reference"].get_zorder() < lines["odometry / KF"].get_zorder()
    assert ct_ax.get_xlabel() == "time (s)" and "cross-track" in ct_ax.get_ylabel()
    ms = data.get("motion/state")  # the panel shows what the table counts: cross-track while driving
    driving_max = max(r["cross_track_m"] for r in ms.rows if r["mode"] == "driving")
    assert _legend(ct_ax) == ["cross-track error", f"max {driving_max:.3f} m", "GPS outage"]
    assert ct_ax.get_ylim()[1] > driving_max  # the max is on the panel
    (span,) = [p for p in ct_ax.patches]
    x0 = span.get_x()
    assert x0 == pytest.approx(OUTAGE[0], abs=0.2) and x0 + span.get_width() == pytest.approx(OUTAGE[1], abs=0.2)


def test_wheel_figure_draws_the_reference_beneath_with_zoom_and_error_panels(data, tmp_path, keep_figures):
    report.plot_wheels(data, tmp_path)
    fig = plt.gcf()
    assert len(fig.axes) == 6  # right and left wheel, tracking error; each over the run and zoomed
    for ax in fig.axes[:4]:
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        ref = lines["reference"]
        assert ref.get_zorder() == REFERENCE_Z
        assert all(ref.get_zorder() < ln.get_zorder() for k, ln in lines.items() if k != "reference")
    assert _legend(fig.axes[0]) == ["reference", "measured", "estimated (KF)"]
    full, zoom = (ax.get_xlim()[1] - ax.get_xlim()[0] for ax in fig.axes[:2])
    assert zoom == pytest.approx(15.0) and full > zoom  # the first 15 s magnified
    assert [t.split(" (")[0] for t in _legend(fig.axes[4])] == ["right", "left"]


def test_lla_figure_has_few_readable_longitude_ticks(data, tmp_path, keep_figures):
    report.plot_lla(data, tmp_path)
    ax = plt.gcf().axes[0]
    plt.gcf().canvas.draw()
    ticks = [t for t in ax.get_xticklabels() if t.get_text()]
    assert 2 <= len(ticks) <= 5
    assert all(t.get_rotation() > 0 for t in ticks)
    boxes = [t.get_window_extent() for t in ticks]
    assert all(a.x1 < b.x0 or a.y1 < b.y0 or b.y1 < a.y0 for a, b in zip(boxes, boxes[1:], strict=False))
    assert {"GPS fix", "start", "end"} <= set(_legend(ax))


def test_ann_figure_says_which_pack_had_no_alarm_and_names_its_outputs(alarmed, tmp_path, keep_figures):
    data = alarmed
    report.plot_ann(data, tmp_path)
    b1, b2 = plt.gcf().axes
    texts = [t.get_text() for t in b2.texts]
    assert texts == ["no ANN alarm, no VT alarm, no CT alarm"]  # battery 2 stayed full
    assert not b1.texts and any(x.startswith("ANN alarm at ") for x in _legend(b1))
    assert {"ANN output 1: collapse", "ANN output 2: stable (no collapse)",
            "γ = 0.2: alarm when output 1 ≥ γ"} <= set(_legend(b1))


def test_soc_figure_zooms_on_the_knee_with_the_true_alarm_band(alarmed, tmp_path, keep_figures):
    data = alarmed
    report.plot_soc(data, tmp_path)
    axes = plt.gcf().axes
    assert len(axes) == 3  # all packs, the knee, the lifetime
    knee = axes[1]
    lo, hi = knee.get_ylim()
    assert hi - lo < 15.0  # a few % of SOC, not 0–100
    (band,) = [p for p in knee.patches]
    y0, y1 = band.get_y(), band.get_y() + band.get_height()
    assert (round(y0, 6), round(y1, 6)) == (7.0, 10.0)
    alarm = next(x for x in _legend(knee) if x.startswith("ANN alarm"))
    soc = data.get("power/state").col("battery1", "soc") * 100.0
    t_alarm = report.first_true(data.get("collapse/battery1"), "alarm")
    j = min(int(np.searchsorted(data.get("power/state").times, t_alarm)), len(soc) - 1)
    assert alarm == f"ANN alarm, battery 1 ({soc[j]:.1f} %)"


def test_source_figure_draws_the_bus_voltage(data, tmp_path, keep_figures):
    report.plot_sources(data, tmp_path, "battery+sc+fc")
    fig = plt.gcf()
    voltage_axes = [ax for ax in fig.axes if ax.get_ylabel() == "voltage (V)"]
    assert voltage_axes and all("bus" in _legend(ax) for ax in voltage_axes)
