"""``hpr report``'s motion figures: the artists a reader needs are there (start marker, GPS outage,
cross-track panel, the reference beneath the measured speeds, zoom and error panels)."""

from __future__ import annotations

import time

import matplotlib.pyplot as plt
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
    assert _legend(ct_ax) == ["cross-track error", "GPS outage"]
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
