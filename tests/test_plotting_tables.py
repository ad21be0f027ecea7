"""The one plotting helper (common.plotting) and the experiments' terminal tables."""

from __future__ import annotations

import re

import numpy as np

from common import plotting
from experiments.report import summary_text, text_table


def _columns(block: str) -> list[list[str]]:
    """Rows of an aligned table split on runs of two or more spaces; the rule line gives the widths."""
    lines = block.splitlines()
    rule = next(i for i, ln in enumerate(lines) if set(ln) <= {"-", " "} and "-" in ln)
    starts = [m.start() for m in re.finditer(r"-+", lines[rule])]
    ends = [m.end() for m in re.finditer(r"-+", lines[rule])]
    rows = []
    for ln in lines[rule - 1:rule] + lines[rule + 1:]:
        assert len(ln) <= ends[-1]
        cells = [ln[a:b].strip() for a, b in zip(starts, ends, strict=True)]
        # nothing but spaces between the columns
        gaps = [ln[b:a] for b, a in zip(ends[:-1], starts[1:], strict=True)]
        assert all(not g.strip() for g in gaps), ln
        rows.append(cells)
    return rows


def test_text_table_aligns_and_parses():
    t = text_table(["controller", "iae", "settling_s"], [["gpc", 18.63, 0.39], ["pid_zn", 19.15, float("inf")]])
    rows = _columns(t)
    assert rows == [["controller", "iae", "settling_s"], ["gpc", "18.63", "0.39"], ["pid_zn", "19.15", "∞"]]


def test_summary_text_prints_tables_not_key_value_walls():
    res = {"noise_rad_s": 1.0, "mission": "loop",
           "without_kf": {"rms_cross_track_m": 0.23, "energy_wh": 3.07, "goal_reached": True},
           "with_kf": {"rms_cross_track_m": 0.224, "energy_wh": 2.32, "goal_reached": True},
           "step": {"gpc": {"iae": 18.6, "ise": 1211.0}, "pi_cc": {"iae": 20.1, "ise": 1213.0}}}
    text = summary_text(res)
    assert "=" not in text and "{" not in text  # no key=value and no raw dicts
    blocks = text.split("\n\n")
    assert blocks[0].splitlines() == ["noise_rad_s: 1", "mission: loop"]
    kf_rows = _columns(blocks[1])
    assert kf_rows[0][1:] == ["without_kf", "with_kf"]
    assert {r[0] for r in kf_rows[1:]} == {"rms_cross_track_m", "energy_wh", "goal_reached"}
    assert blocks[2].splitlines()[0] == "step"
    step_rows = _columns("\n".join(blocks[2].splitlines()[1:]))
    assert step_rows[0] == ["", "iae", "ise"] and step_rows[1] == ["gpc", "18.6", "1211"]


def test_reference_is_drawn_beneath_and_marks_are_in_the_legend(tmp_path):
    t = np.linspace(0, 10, 101)
    with plotting.figure(tmp_path / "f.png", 2, sharex=True, height_ratios=(2, 1)) as ax:
        ax[0].plot(t, np.sin(t), label="measured")
        ref = plotting.reference(ax[0], t, np.sin(t))
        plotting.shade_spans(ax[0], plotting.spans_where(t, (t > 2) & (t < 3)), "GPS outage")
        plotting.mark_events(ax[1], [(5.0, "switch-over")])
        plotting.zoom_inset(ax[0], 1.0, 2.0, lambda ins: ins.plot(t, np.sin(t)))
        plotting.style(ax[0], legend=True)
        measured = ax[0].get_lines()[0]
        assert ref.get_zorder() < measured.get_zorder()
        assert [x.get_text() for x in ax[0].get_legend().get_texts()] == ["measured", "reference", "GPS outage"]
        assert len(ax[0].figure.axes) == 2 and len(ax[0].child_axes) == 1  # two panels, one inset
    assert (tmp_path / "f.png").stat().st_size > 1000
    assert plotting.spans_where(t, (t > 2) & (t < 3)) == [(2.1, 3.0)]
