"""Foxglove services that operate the robot: each is the bus command the CLI sends, unchanged.

``hpr/<robot>/power_manager/set_sources`` ``{"configuration": "battery+fc"}`` →
``power_manager/cmd`` ``{"op": "set-sources", "configuration": …}`` (as ``hpr power set-sources``);
``hpr/<robot>/power_manager/reset_soc`` ``{"pack": "battery1", "soc": 1.0}`` → ``{"op": "reset-soc", …}``
(as ``hpr power reset-soc``); ``hpr/<robot>/power_manager/status`` ``{}`` → ``{"op": "status"}``;
``hpr/<robot>/collapse_detector/reset`` ``{"pack": "battery1"}`` (or ``""``: both) →
``collapse_detector/reset`` with the pack as payload. The viewer checks only that the request is a
JSON object; every check of what the command may do (interlocks, plausibility, the pack names) is
the receiving service's, exactly as for the CLI. The reply is the service's JSON reply; a refusal
by the service is its ``{"ok": false, "error": …}`` (or ``{"error": …}``) reply, and no answer
within the timeout is a failed call.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from common import keys

CONFIGURATIONS = ["battery", "battery+sc", "battery+fc", "battery+sc+fc"]


class CallFailed(Exception):
    """No answer, or a request that is not a JSON object: the Foxglove call fails with this text."""


@dataclass(frozen=True)
class Command:
    name: str  # after hpr/<robot>/
    query: keys.Query
    request_schema: dict[str, Any]
    to_payload: Callable[[dict[str, Any]], bytes]

    def service_name(self, robot: str) -> str:
        return f"{keys.ROOT}/{robot}/{self.name}"


def _obj(properties: dict[str, Any], required: list[str]) -> dict[str, Any]:
    return {"type": "object", "properties": properties, "required": required}


COMMANDS: tuple[Command, ...] = (
    Command("power_manager/set_sources", keys.POWER_CMD,
            _obj({"configuration": {"type": "string", "enum": CONFIGURATIONS}}, ["configuration"]),
            lambda r: json.dumps({**r, "op": "set-sources"}).encode()),
    Command("power_manager/reset_soc", keys.POWER_CMD,
            _obj({"pack": {"type": "string", "enum": ["battery1", "battery2"]},
                  "soc": {"type": "number", "minimum": 0.0, "maximum": 1.0, "default": 1.0}}, ["pack"]),
            lambda r: json.dumps({"soc": 1.0, **r, "op": "reset-soc"}).encode()),
    Command("power_manager/status", keys.POWER_CMD, _obj({}, []), lambda r: json.dumps({"op": "status"}).encode()),
    Command("collapse_detector/reset", keys.COLLAPSE_RESET,
            _obj({"pack": {"type": "string", "enum": ["", "battery1", "battery2"], "default": ""}}, []),
            lambda r: str(r.get("pack", "")).encode()),
)
QUERIES: tuple[keys.Query, ...] = tuple(dict.fromkeys(c.query for c in COMMANDS))
RESPONSE_SCHEMA: dict[str, Any] = {"type": "object", "description": "the service's JSON reply"}


def parse(payload: bytes) -> dict[str, Any]:
    try:
        req = json.loads(payload) if payload.strip() else {}
    except (ValueError, UnicodeDecodeError):
        raise CallFailed("request is not JSON") from None
    if not isinstance(req, dict):
        raise CallFailed("request must be a JSON object")
    return req


def call(cmd: Command, robot: str, payload: bytes, query: Callable[[str, bytes], tuple[bool, bytes] | None]) -> bytes:
    """Run ``cmd`` with the Foxglove request ``payload`` through ``query(key, payload)`` (→ (ok, reply
    bytes), None for no answer); returns the reply to hand back, raises CallFailed."""
    answer = query(cmd.query.key(robot), cmd.to_payload(parse(payload)))
    if answer is None:
        raise CallFailed(f"no answer from {cmd.query.service} on {cmd.query.key(robot)}")
    ok, reply = answer
    if ok:
        return reply
    try:  # an error reply of the runner: {"error": "..."}: handed back as the service said it
        json.loads(reply)
        return reply
    except (ValueError, UnicodeDecodeError):
        return json.dumps({"ok": False, "error": reply.decode(errors="replace")}).encode()
