"""Zenoh session and typed publish/subscribe (README.md, "The bus"; keys in docs/bus.md).

Session config, in order: an explicit ``--zenoh-config`` JSON5 file, the ``ZENOH_CONFIG``
environment variable (a file path), or the default — a peer on loopback only, multicast scouting
off, listening on an ephemeral loopback port *and* on the rendezvous ``tcp/127.0.0.1:7447``
(``exit_on_failure: false``: the first service binds it, the rest connect to it). Gossip then
links every pair of peers, so the mesh survives the rendezvous holder dying (tests/test_stack_mesh.py).
``HPR_RENDEZVOUS`` overrides the rendezvous endpoint (tests use their own port).

Payloads are JSON of a :mod:`common.messages` model with encoding ``application/json;<Model>``.
A payload that fails to decode or validate is dropped and counted per key, and logged at most
once per key per minute — it never raises into the service.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh
from pydantic import ValidationError

from common import keys
from common.messages import Message

log = logging.getLogger("hpr.bus")

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"
ENCODING_PREFIX = "application/json;"
REJECT_LOG_PERIOD_S = 60.0

M = TypeVar("M", bound=Message)


def default_config(rendezvous: str | None = None) -> zenoh.Config:
    """Loopback peer config: listen on the rendezvous and an ephemeral port, connect to the rendezvous."""
    rv = rendezvous or os.environ.get("HPR_RENDEZVOUS") or DEFAULT_RENDEZVOUS
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([rv, "tcp/127.0.0.1:0"]))
    conf.insert_json5("listen/exit_on_failure", "false")
    conf.insert_json5("connect/endpoints", json.dumps([rv]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    return conf


def load_config(path: str | Path | None = None, rendezvous: str | None = None) -> zenoh.Config:
    """Zenoh config from ``path``, else ``$ZENOH_CONFIG``, else :func:`default_config`."""
    chosen = path or os.environ.get("ZENOH_CONFIG")
    if chosen:
        p = Path(chosen)
        if not p.is_file():
            raise FileNotFoundError(f"zenoh config {p}: no such file")
        try:
            return zenoh.Config.from_file(str(p))
        except Exception as exc:  # zenoh raises ZError with a multi-line text
            raise ValueError(f"zenoh config {p}: {str(exc).splitlines()[0]}") from None
    return default_config(rendezvous)


def open_session(path: str | Path | None = None, rendezvous: str | None = None) -> zenoh.Session:
    return zenoh.open(load_config(path, rendezvous))


def encoding_for(model: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding(ENCODING_PREFIX + model.__name__)


def encode(msg: Message) -> bytes:
    return msg.model_dump_json().encode()


class RejectCounter:
    """Per-key counts of rejected payloads, logging each key at most once per period."""

    def __init__(self, period_s: float = REJECT_LOG_PERIOD_S) -> None:
        self.counts: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        self._period = period_s
        self._lock = threading.Lock()

    def reject(self, key: str, why: str) -> None:
        with self._lock:
            self.counts[key] += 1
            now = time.monotonic()
            last = self._last_log.get(key)
            if last is None or now - last >= self._period:
                self._last_log[key] = now
                log.warning("rejected payload on %s (%d so far): %s", key, self.counts[key], why)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def decode(model: type[M], payload: bytes, encoding: str | None) -> M:
    """Validate ``payload`` as ``model``; raises ValueError with a one-line reason."""
    if encoding and encoding.startswith(ENCODING_PREFIX):
        named = encoding[len(ENCODING_PREFIX):]
        if named and named != model.__name__:
            raise ValueError(f"encoding names schema {named}, expected {model.__name__}")
    try:
        return model.model_validate_json(payload)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(x) for x in first.get("loc", ())) or "<root>"
        raise ValueError(f"{model.__name__}: {loc}: {first.get('msg')}") from None


class Publisher(Generic[M]):
    """Typed publisher: sets ``seq`` if left at 0 and ``stamp`` if left at 0."""

    def __init__(self, session: zenoh.Session, key: str, model: type[M], clock_ns: Callable[[], int]) -> None:
        self.key = key
        self.model = model
        self._pub = session.declare_publisher(key, encoding=encoding_for(model))
        self._clock_ns = clock_ns
        self.seq = 0
        self.count = 0

    def put(self, msg: M) -> M:
        if type(msg) is not self.model:
            raise TypeError(f"{self.key} carries {self.model.__name__}, not {type(msg).__name__}")
        if msg.seq == 0:
            msg.seq = self.seq
        if msg.stamp == 0:
            msg.stamp = self._clock_ns()
        self.seq = msg.seq + 1
        self._pub.put(encode(msg))
        self.count += 1
        return msg

    def undeclare(self) -> None:
        self._pub.undeclare()


class Subscription(Generic[M]):
    """A typed subscriber; ``handler(msg, key)`` runs in the Zenoh callback thread."""

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        model: type[M],
        handler: Callable[[M, str], Any],
        rejects: RejectCounter,
    ) -> None:
        self.key_expr = key_expr
        self.model = model
        self.received = 0
        self._handler = handler
        self._rejects = rejects
        # direct: the callback runs in the Zenoh thread that received the sample (no extra Python thread and
        # wake-up per delivery); it only decodes and hands over (runner queue) or does O(1) inline work
        self._sub = session.declare_subscriber(key_expr, zenoh.handlers.Callback(self._on_sample, indirect=False))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = decode(self.model, sample.payload.to_bytes(), str(sample.encoding))
        except ValueError as exc:
            self._rejects.reject(key, str(exc))
            return
        self.received += 1
        try:
            self._handler(msg, key)
        except Exception:  # a handler bug must not kill the Zenoh thread silently
            log.exception("handler for %s failed", key)

    def undeclare(self) -> None:
        self._sub.undeclare()


class Bus:
    """Typed access to one Zenoh session for one robot."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        clock_ns: Callable[[], int] = time.time_ns,
        rejects: RejectCounter | None = None,
    ) -> None:
        self.session = session
        self.robot = keys.check_id(robot, "robot id")
        self.clock_ns = clock_ns
        self.rejects = rejects or RejectCounter()
        self._declared: list[Any] = []

    def publisher(self, topic: keys.Topic, **params: str) -> Publisher:
        pub = Publisher(self.session, topic.key(self.robot, **params), topic.model, self.clock_ns)
        self._declared.append(pub)
        return pub

    def subscribe(
        self, topic: keys.Topic, handler: Callable[[Any, str], Any], *, robot: str | None = None, **params: str
    ) -> Subscription:
        """Subscribe to ``topic`` (``params`` fill placeholders; missing ones match ``*``)."""
        robot = robot or self.robot
        if params:
            key_expr = topic.key(robot, **params)
        else:
            key_expr = topic.pattern(robot)
        sub = Subscription(self.session, key_expr, topic.model, handler, self.rejects)
        self._declared.append(sub)
        return sub

    def close(self) -> None:
        for ent in reversed(self._declared):
            try:
                ent.undeclare()
            except Exception:  # already gone with the session
                pass
        self._declared.clear()


def wait_for_liveliness(session: zenoh.Session, key_expr: str, timeout_s: float) -> bool:
    """Block until a liveliness token matching ``key_expr`` is alive, or the timeout passes."""
    seen = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    sub = session.liveliness().declare_subscriber(key_expr, on_token, history=True)
    try:
        return seen.wait(timeout_s)
    finally:
        sub.undeclare()
