"""Foxglove services that operate the robot: each is the bus command the CLI sends, unchanged.

``hpr/<robot>/power_manager/set_sources`` ``{"configuration": "battery+fc"}`` →
``power_manager/cmd`` ``{"op": "set-sources", "configuration": …}`` (as ``hpr power set-sources``);
``hpr/<robot>/power_manager/reset_soc`` ``{"pack": "battery1", "soc": 1.0}`` → ``{"op": "reset-soc", …}``
(as ``hpr power reset-soc``); ``hpr/<robot>/power_manager/status`` ``{}`` → ``{"op": "status"}``;
``hpr/<robot>/collapse_detector/reset`` ``{"pack": "battery1"}`` (or ``""``: both) →
``collapse_detector/reset`` with the pack as payload.

The Foxglove WebSocket protocol authenticates no client, so a call that changes the robot carries the
operator's token in its request (``"token": "…"``, docs/viewer.md, "Operating the robot"): the viewer
compares its SHA-256 with the digest it was given (:func:`token_digest`), strips it and forwards the
rest; without it the call is refused here and never reaches the bus. ``status`` changes nothing and
needs no token. Every request is bounded (size and depth before parsing) and rate-limited per client
and in all (:class:`CallGate`). Every check of what the command may do (interlocks, plausibility, the
pack names) is the receiving service's, exactly as for the CLI; its refusal is its
``{"ok": false, "error": …}`` (or ``{"error": …}``) reply, and no answer within the timeout is a
failed call.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common import keys
from common.bus import parse_query_json

# A Foxglove request is a command of a few dozen bytes; 4 KiB leaves room and refuses a 1 MiB one unparsed.
MAX_REQUEST_BYTES = 4096
TOKEN_FIELD = "token"

CONFIGURATIONS = ["battery", "battery+sc", "battery+fc", "battery+sc+fc"]


class CallFailed(Exception):
    """No answer, or a request that is not a JSON object: the Foxglove call fails with this text."""


@dataclass(frozen=True)
class Command:
    name: str  # after hpr/<robot>/
    query: keys.Query
    request_schema: dict[str, Any]
    to_payload: Callable[[dict[str, Any]], bytes]
    changes: bool = True  # changes the robot: needs the operator's token

    def service_name(self, robot: str) -> str:
        return f"{keys.ROOT}/{robot}/{self.name}"


def _obj(properties: dict[str, Any], required: list[str], changes: bool = True) -> dict[str, Any]:
    if changes:
        properties = {**properties, TOKEN_FIELD: {"type": "string", "description": "the operator's token "
                                                  "(docs/viewer.md, \"Operating the robot\")"}}
        required = [*required, TOKEN_FIELD]
    return {"type": "object", "properties": properties, "required": required}


COMMANDS: tuple[Command, ...] = (
    Command("power_manager/set_sources", keys.POWER_CMD,
            _obj({"configuration": {"type": "string", "enum": CONFIGURATIONS}}, ["configuration"]),
            lambda r: json.dumps({**r, "op": "set-sources"}).encode()),
    Command("power_manager/reset_soc", keys.POWER_CMD,
            _obj({"pack": {"type": "string", "enum": ["battery1", "battery2"]},
                  "soc": {"type": "number", "minimum": 0.0, "maximum": 1.0, "default": 1.0}}, ["pack"]),
            lambda r: json.dumps({"soc": 1.0, **r, "op": "reset-soc"}).encode()),
    Command("power_manager/status", keys.POWER_CMD, _obj({}, [], changes=False),
            lambda r: json.dumps({"op": "status"}).encode(), changes=False),
    Command("collapse_detector/reset", keys.COLLAPSE_RESET,
            _obj({"pack": {"type": "string", "enum": ["", "battery1", "battery2"], "default": ""}}, []),
            lambda r: str(r.get("pack", "")).encode()),
)
QUERIES: tuple[keys.Query, ...] = tuple(dict.fromkeys(c.query for c in COMMANDS))
RESPONSE_SCHEMA: dict[str, Any] = {"type": "object", "description": "the service's JSON reply"}


def token_digest(token: str) -> str:
    """SHA-256 (hex) of the operator's token: what the viewer holds instead of the token itself."""
    return hashlib.sha256(token.strip().encode()).hexdigest()


def parse(payload: bytes) -> dict[str, Any]:
    if not payload.strip():
        return {}
    try:
        req = parse_query_json(payload, MAX_REQUEST_BYTES)
    except ValueError as exc:
        raise CallFailed(str(exc)) from None
    if not isinstance(req, dict):
        raise CallFailed("request must be a JSON object")
    return req


def authorize(cmd: Command, req: dict[str, Any], digest: str | None) -> dict[str, Any]:
    """The request without its token; CallFailed unless ``cmd`` changes nothing or the token's digest is ``digest``."""
    token = req.pop(TOKEN_FIELD, None)
    if not cmd.changes:
        return req
    if digest is None:
        raise CallFailed("refused: this view is read-only (start it with --operate to operate the robot)")
    if not isinstance(token, str) or not hmac.compare_digest(token_digest(token), digest):
        raise CallFailed(f"refused: {cmd.name} changes the robot and needs the operator's token "
                         f'("{TOKEN_FIELD}" in the request, docs/viewer.md)')
    return req


def call(cmd: Command, robot: str, payload: bytes, query: Callable[[str, bytes], tuple[bool, bytes] | None],
         digest: str | None = None) -> bytes:
    """Run ``cmd`` with the Foxglove request ``payload`` through ``query(key, payload)`` (→ (ok, reply
    bytes), None for no answer) once :func:`authorize` lets it; returns the reply, raises CallFailed."""
    req = authorize(cmd, parse(payload), digest)
    answer = query(cmd.query.key(robot), cmd.to_payload(req))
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


@dataclass
class _Bucket:
    tokens: float
    at: float


@dataclass
class CallGate:
    """Bounds the work calls can cause: ``per_client_per_s`` calls per second per client (bursts of
    ``burst``), ``total_per_s`` in all, and ``in_flight`` calls at a time (each holds a bus query
    for up to the call timeout). :meth:`admit` says why a call is refused (None: go, then :meth:`done`)."""

    per_client_per_s: float = 2.0
    burst: int = 5
    total_per_s: float = 10.0
    in_flight: int = 2
    clock: Callable[[], float] = time.monotonic
    _clients: dict[int, _Bucket] = field(default_factory=dict)
    _total: _Bucket | None = None
    _running: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def _take(self, b: _Bucket, rate: float, cap: float, now: float) -> bool:
        b.tokens = min(cap, b.tokens + (now - b.at) * rate)
        b.at = now
        if b.tokens >= 1.0:
            b.tokens -= 1.0
            return True
        return False

    def admit(self, client: int) -> str | None:
        now = self.clock()
        with self._lock:
            if self._running >= self.in_flight:
                return f"busy: {self._running} call(s) in progress, try again"
            mine = self._clients.get(client)
            if mine is None:
                if len(self._clients) >= 1024:  # clients come and go: forget the idle ones
                    self._clients = {c: b for c, b in self._clients.items() if now - b.at < 60.0}
                mine = self._clients[client] = _Bucket(float(self.burst), now)
            total = self._total or _Bucket(float(self.burst) * 2, now)
            self._total = total
            if not self._take(mine, self.per_client_per_s, self.burst, now):
                return f"rate limit: at most {self.per_client_per_s:g} calls/s per client"
            if not self._take(total, self.total_per_s, self.burst * 2, now):
                mine.tokens += 1.0  # not this client's fault: give its token back
                return f"rate limit: at most {self.total_per_s:g} calls/s in all"
            self._running += 1
            return None

    def done(self) -> None:
        with self._lock:
            self._running -= 1
