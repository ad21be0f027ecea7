"""Operator commands on ``hpr/<robot>/power_manager/cmd`` (pure: the service wires the queryable).

Request: a JSON object, or ``op=…;pack=…;soc=…`` query parameters when the payload is empty.

- ``{"op": "status"}`` → ``{"ok": true, "status": …, "state": <PowerState>, "state_file": …, "counters": …}``
- ``{"op": "set-sources", "configuration": "battery+fc"}`` → ``{"ok": true, "configuration", "active_pack",
  "target", "phase"}``
- ``{"op": "reset-soc", "pack": "battery1", "soc": 1.0}`` → ``{"ok": true, "pack", "soc"}``

A command that cannot be carried out is the reply ``{"ok": false, "error": "<one line>"}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl

from common.bus import parse_query_json
from services.power_manager.manager import CommandError, PowerManager
from services.power_manager.switchover import Action


@dataclass
class Outcome:
    reply: dict[str, Any]
    actions: list[Action] = field(default_factory=list)  # relay commands and notes to publish
    refused: bool = False
    op: str = ""


def parse_request(payload: bytes, parameters: str) -> dict[str, Any]:
    """The request object; raises CommandError (or ValueError for bad JSON) with a one-line reason."""
    req = parse_query_json(payload) if payload.strip() else dict(parse_qsl(parameters, separator=";"))
    if not isinstance(req, dict):
        raise CommandError("request must be a JSON object")
    if "soc" in req and isinstance(req["soc"], str):
        req["soc"] = float(req["soc"])  # from query parameters
    return req


def execute(mgr: PowerManager, req: dict[str, Any], now_ns: int, *, state_file: str = "",
            counters: dict[str, int] | None = None) -> Outcome:
    """Carry out one request on ``mgr``; never raises for a bad request."""
    try:
        return _execute(mgr, req, now_ns, state_file, counters or {})
    except (CommandError, ValueError) as exc:
        return Outcome({"ok": False, "error": str(exc).splitlines()[0]}, refused=True)


def handle(mgr: PowerManager, payload: bytes, parameters: str, now_ns: int, *, state_file: str = "",
           counters: dict[str, int] | None = None) -> Outcome:
    """Parse and carry out one query."""
    try:
        req = parse_request(payload, parameters)
    except (CommandError, ValueError) as exc:
        return Outcome({"ok": False, "error": str(exc).splitlines()[0]}, refused=True)
    return execute(mgr, req, now_ns, state_file=state_file, counters=counters)


def _execute(mgr: PowerManager, req: dict[str, Any], t: int, state_file: str, counters: dict[str, int]) -> Outcome:
    op = req.get("op")
    if op == "status":
        return Outcome({"ok": True, "status": mgr.status(), "state": mgr.state(t).model_dump(mode="json"),
                        "state_file": state_file, "counters": dict(counters)})
    if op == "set-sources":
        conf = req.get("configuration")
        if not isinstance(conf, str):
            raise CommandError("set-sources needs a string 'configuration'")
        actions = mgr.set_sources(conf, t)
        return Outcome({"ok": True, "configuration": mgr.configuration, "active_pack": mgr.active_pack,
                        "target": mgr.target_pattern().as_dict(), "phase": mgr.seq.phase.value}, actions)
    if op == "reset-soc":
        pack, soc = req.get("pack"), req.get("soc", 1.0)
        if not isinstance(pack, str) or isinstance(soc, bool) or not isinstance(soc, int | float):
            raise CommandError("reset-soc needs 'pack' (battery1/battery2) and a numeric 'soc'")
        actions = mgr.reset_soc(pack, float(soc))
        return Outcome({"ok": True, "pack": pack, "soc": mgr.packs[pack].soc}, actions, op=op)
    raise CommandError(f"unknown op {op!r} (status, set-sources, reset-soc)")
