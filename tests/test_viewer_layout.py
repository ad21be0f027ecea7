"""deploy/foxglove/hpr.json: in step with its generator, and every topic, field and service it names is one the
viewer serves (the fields checked against the models' JSON Schemas)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

from common import keys
from common.docs import all_services
from common.messages import json_schema
from services.recorder.mcapfile import inline_refs
from services.viewer import channels, commands, derive, layout
from tests.conftest import ROOT

FILE = ROOT / "deploy" / "foxglove" / "hpr.json"


def walk(node: Any) -> Iterator[dict]:
    if isinstance(node, dict):
        yield node
        for v in node.values():
            yield from walk(v)
    elif isinstance(node, list):
        for v in node:
            yield from walk(v)


def test_committed_layout_matches_the_generator():
    assert FILE.read_text() == layout.render("r1"), "python -m services.viewer.layout > deploy/foxglove/hpr.json"


def test_every_path_topic_and_service_in_the_layout_is_served():
    doc = json.loads(FILE.read_text())
    served = set(channels.known_keys("r1", [d.name for d in all_services()]))
    derived = {derive.derived_topic(keys.GPS_FIX.key("r1")), derive.tf_topic("r1"), derive.scene_topic("r1")}
    panels = [n for n in walk(doc) if n.get("type") == "panel"]
    kinds = {p["panelType"] for p in panels}
    assert kinds == {"Map", "ThreeDee", "Plot", "StateTransitions", "Log", "ServiceCall", "TopicGraph"}, kinds
    values = [s["value"] for p in panels for s in (p.get("config") or {}).get("paths", [])]
    assert len(values) >= 25
    for value in values:
        topic, _, field = value.partition(".")
        assert topic in served, value
        schema = inline_refs(json_schema(keys.topic_for_key(topic).model))
        node = schema
        for part in field.split("."):
            node = node["properties"][part]
            node = next((a for a in node.get("anyOf", []) if a.get("type") != "null"), node)
        assert node.get("type") in ("number", "integer", "boolean"), value  # plottable
    map_cfg = next(p["config"] for p in panels if p["panelType"] == "Map")
    assert map_cfg["followTopic"] in derived
    three = next(p["config"] for p in panels if p["panelType"] == "ThreeDee")
    assert set(three["topics"]) <= derived and three["fixedFrame"] == derive.ENU_FRAME
    names = {c.service_name("r1") for c in commands.COMMANDS}
    calls = [p["config"] for p in panels if "serviceName" in (p.get("config") or {})]
    assert calls and all(c["serviceName"] in names for c in calls)
    for c in calls:
        json.loads(c["requestPayload"])
