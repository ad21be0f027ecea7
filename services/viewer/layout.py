"""The Foxglove layout users import (deploy/foxglove/hpr.json), built with foxglove-sdk's ``foxglove.layouts``.

``python -m services.viewer.layout > deploy/foxglove/hpr.json`` writes it for robot ``r1`` (the
default id; ``--robot R`` for another); a test keeps the committed file in step and checks that every
topic it names is one the viewer advertises. Tabs:

- Drive: the Map with the GPS track (``foxglove.LocationFix``), the 3D view of the mission path and
  the robot in the ENU frame, and wheel speeds reference / measured / estimated per wheel (thesis Fig. 53–54);
- Power: each source's terminal voltage and current, the bus voltage, SOC per pack, the collapse
  network output against γ per pack and the relay states S1–S4 (thesis Fig. 55–82);
- Events: the event log (every ``*/events`` as ``foxglove.Log``), the operator's services
  (set sources, reset a pack's SOC, reset the collapse detector) and the topic graph.

The committed layout carries no secret: its buttons are refused until the view operates and a call
carries the operator's token. ``--token-file FILE`` (the run's or robot's ``operator-token``) writes a
layout whose buttons carry it — a private file, written owner-only with ``--out``.
"""

from __future__ import annotations

import argparse
import sys

import foxglove.layouts as fl

from common import keys
from common.messages import PACKS, SOURCES
from services.viewer import commands, derive

CONFIGURATION_BUTTONS = commands.CONFIGURATIONS


def _plot(title: str, series: list[tuple[str, str]], y_label: str = "") -> fl.PlotPanel:
    """A plot of message paths over mission time (each channel's log time is the message stamp)."""
    paths = [fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime") for path, label in series]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True, legend_display="top",
                                                          x_axis_label="mission time", **(
                                                              {"y_axis_label": y_label} if y_label else {})))


def _split(direction: str, *items: fl.BasePanel | fl.SplitContainer | fl.TabContainer) -> fl.SplitContainer:
    return fl.SplitContainer(direction=direction, items=[fl.SplitItem(content=c) for c in items])  # type: ignore[arg-type]


def _request(fields: dict, token: str | None) -> str:
    import json

    return json.dumps({**fields, **({commands.TOKEN_FIELD: token} if token else {})})


def build(robot: str = "r1", token: str | None = None) -> fl.Layout:
    k = {t: t.key(robot) for t in keys.ALL_TOPICS if "{" not in t.suffix}
    power, state, relays, motion = k[keys.POWER], k[keys.POWER_STATE], k[keys.RELAYS], k[keys.MOTION_STATE]
    fix = derive.derived_topic(k[keys.GPS_FIX])
    drive = _split(
        "row",
        _split("column",
               fl.MapPanel(title="GPS track", config=fl.MapConfig(follow_topic=fix, topic_config={
                   fix: fl.MapTopicSettings(history_mode="all")})),
               fl.ThreeDeePanel(title="path and robot (ENU)", config=fl.ThreeDeeConfig(
                   fixed_frame=derive.ENU_FRAME, follow_tf=derive.BODY_FRAME, follow_mode="follow-position",
                   topics={derive.scene_topic(robot): fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))),
        _split("column",
               _plot("left wheel [rad/s] (Fig. 53)", [(f"{motion}.left_ref", "reference"),
                                                      (f"{motion}.left_meas", "measured"),
                                                      (f"{motion}.left_est", "estimated (KF)")]),
               _plot("right wheel [rad/s] (Fig. 54)", [(f"{motion}.right_ref", "reference"),
                                                       (f"{motion}.right_meas", "measured"),
                                                       (f"{motion}.right_est", "estimated (KF)")]),
               _plot("cross-track error [m]", [(f"{motion}.cross_track_m", "cross-track")])),
    )
    collapse = [keys.COLLAPSE.key(robot, pack=p) for p in PACKS]
    power_tab = _split(
        "row",
        _split("column",
               _plot("source voltage [V]", [(f"{power}.{s}.voltage", s) for s in SOURCES] +
                     [(f"{power}.bus_v", "bus")]),
               _plot("source current [A]", [(f"{power}.{s}.current", s) for s in SOURCES] +
                     [(f"{power}.load_a", "load")])),
        _split("column",
               _plot("SOC per pack", [(f"{state}.{p}.soc", p) for p in PACKS]),
               _plot("collapse network output vs γ", [(f"{c}.output1", f"{p} output 1") for c, p in
                                                      zip(collapse, PACKS, strict=True)] +
                     [(f"{collapse[0]}.gamma", "γ")]),
               fl.StateTransitionsPanel(title="relays S1–S4", config=fl.StateTransitionsConfig(paths=[
                   fl.StateTransitionsSeries(value=f"{relays}.{s}", label=s, timestamp_method="receiveTime")
                   for s in SOURCES]))),
    )
    service = {c.name: c.service_name(robot) for c in commands.COMMANDS}
    calls = [fl.ServiceCallPanel(title=f"sources: {conf}", config=fl.ServiceCallConfig(
        service_name=service["power_manager/set_sources"], request_payload=_request({"configuration": conf}, token),
        button_text=f"set {conf}")) for conf in CONFIGURATION_BUTTONS]
    calls += [fl.ServiceCallPanel(title=f"reset {p} SOC", config=fl.ServiceCallConfig(
        service_name=service["power_manager/reset_soc"], request_payload=_request({"pack": p, "soc": 1.0}, token),
        button_text=f"{p} charged (SOC 1.0)")) for p in PACKS]
    calls.append(fl.ServiceCallPanel(title="reset the collapse detector", config=fl.ServiceCallConfig(
        service_name=service["collapse_detector/reset"], request_payload=_request({"pack": ""}, token),
        button_text="reset both packs")))
    events = _split("row", fl.LogPanel(title="events", config=fl.LogConfig(show_name=True)),
                    _split("column", *calls), fl.TopicGraphPanel(title="who publishes what"))
    return fl.Layout(content=fl.TabContainer(tabs=[fl.TabItem(title="Drive", content=drive),
                                                   fl.TabItem(title="Power", content=power_tab),
                                                   fl.TabItem(title="Events", content=events)]))


def render(robot: str = "r1", token: str | None = None) -> str:
    import json

    return json.dumps(json.loads(build(robot, token).to_json()), indent=1) + "\n"


if __name__ == "__main__":
    import os
    from pathlib import Path

    ap = argparse.ArgumentParser(description="write the Foxglove layout for a robot id")
    ap.add_argument("--robot", default="r1")
    ap.add_argument("--token-file", help="the operator-token file: the layout's buttons carry it (keep it private)")
    ap.add_argument("--out", help="write here (owner-only) instead of stdout")
    a = ap.parse_args()
    text = render(a.robot, Path(a.token_file).read_text().strip() if a.token_file else None)
    if a.out:
        fd = os.open(a.out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
