"""The bus → Foxglove bridge: a bounded hand-off queue, one forwarder thread, one channel per key.

Zenoh's threads only append ``(key, payload, encoding)`` to a bounded queue (oldest dropped and
counted when full) and return; the forwarder thread drains it every ``flush_period_s`` and logs each
payload, as received, on its key's channel (created on first sight, never closed: keys that go silent
stay advertised), with MCAP/Foxglove log time = the message's ``stamp`` (mission time), then the
derived Foxglove messages (:mod:`services.viewer.derive`) for the keys that have them. The server
(foxglove-sdk) keeps a bounded backlog per client and drops that client's oldest messages when it
falls behind, so a stalled browser never blocks the forwarder, let alone the bus.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import foxglove

from common import bus as busmod
from common import keys
from services.recorder.mcapfile import fast_header
from services.viewer import derive
from services.viewer.channels import ChannelSpec, spec_for

log = logging.getLogger("hpr.viewer")

# Derived channels: bus topic → (schema, function(msg, key) → bytes | None, derived topic(key)).
_Derived = tuple[foxglove.Schema, Callable[[Any, str], bytes | None], Callable[[str], str]]
_DERIVED: dict[keys.Topic, _Derived] = {
    keys.GPS_FIX: (derive.LOCATION_FIX, lambda msg, _k: derive.location_fix(msg), derive.derived_topic),
    keys.EVENTS: (derive.LOG, derive.log, derive.derived_topic),
    keys.POWER_EVENTS: (derive.LOG, derive.log, derive.derived_topic),
    keys.MOTION_STATE: (derive.FRAME_TRANSFORMS, lambda msg, _k: derive.pose_transform(msg),
                        lambda k: derive.tf_topic(k.split("/")[1])),
    keys.MISSION: (derive.SCENE_UPDATE, lambda msg, _k: derive.mission_scene(msg),
                   lambda k: derive.scene_topic(k.split("/")[1])),
}
DERIVED_TOPICS = tuple(_DERIVED)


def _channel(topic: str, schema: foxglove.Schema | None, encoding: str, context: foxglove.Context | None,
             metadata: dict[str, str] | None = None) -> foxglove.Channel:
    return foxglove.Channel(topic, schema=schema if schema is not None else {}, message_encoding=encoding,
                            context=context, metadata=metadata)


class Bridge:
    """Owns the queue, the forwarder thread and the channels; feed it with :meth:`on_sample`."""

    def __init__(self, *, queue: int, flush_period_s: float, context: foxglove.Context | None = None,
                 on_time: Callable[[int], None] | None = None) -> None:
        self.context = context
        self.flush_period_s = flush_period_s
        self.counters: Counter[str] = Counter()
        self.rejects = busmod.RejectCounter()
        self._q: deque[tuple[str, bytes, str]] = deque(maxlen=queue)
        self._lock = threading.Lock()
        self._channels: dict[str, foxglove.Channel | None] = {}
        self._derived: dict[str, foxglove.Channel] = {}
        self._last_derived: dict[str, tuple[bytes, int]] = {}  # derived topic → last (message, log time)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="viewer-forwarder", daemon=True)
        self._on_time = on_time
        self.now_ns = 0  # latest stamp forwarded (mission time)
        self.max_queued = 0

    # --- Zenoh side ----------------------------------------------------------------------
    def on_sample(self, sample: Any) -> None:
        """Zenoh callback: hand the sample over, drop the oldest if the queue is full."""
        item = (str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding))
        q = self._q
        with self._lock:
            self.counters["received"] += 1
            if len(q) == q.maxlen:
                self.counters["dropped"] += 1
            q.append(item)

    # --- channels ------------------------------------------------------------------------
    def advertise(self, key: str, encoding: str = "") -> foxglove.Channel | None:
        """The channel of ``key`` (created if new; None for keys that are not shown)."""
        ch = self._channels.get(key, False)
        if ch is not False:
            return ch  # type: ignore[return-value]
        spec: ChannelSpec | None = spec_for(key, encoding or self._default_encoding(key))
        if spec is None:
            self._channels[key] = None
            return None
        schema = foxglove.Schema(name=spec.schema_name, encoding="jsonschema", data=spec.schema) if spec.model else None
        ch = self._channels[key] = _channel(spec.topic, schema, "json", self.context)
        self.counters["channels"] = sum(1 for c in self._channels.values() if c is not None)
        topic = keys.topic_for_key(key)
        if topic in _DERIVED:
            dschema, _fn, dtopic = _DERIVED[topic]
            name = dtopic(key)
            if name not in self._derived:
                self._derived[name] = _channel(name, dschema, "protobuf", self.context,
                                               {"derived": "true", "source_topic": key})
        return ch

    @staticmethod
    def _default_encoding(key: str) -> str:
        topic = keys.topic_for_key(key)
        return busmod.ENCODING_PREFIX + topic.model.__name__ if topic else ""

    @property
    def topics(self) -> list[str]:
        return [k for k, c in self._channels.items() if c is not None] + list(self._derived)

    # --- forwarder -----------------------------------------------------------------------
    def start(self) -> Bridge:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.wait(self.flush_period_s):
            self.drain()

    def drain(self) -> int:
        """Forward everything queued now; returns how many samples."""
        q = self._q
        n = len(q)
        self.max_queued = max(self.max_queued, n)
        before = self.now_ns
        for _ in range(n):
            try:
                key, payload, encoding = q.popleft()
            except IndexError:
                break
            try:
                self.forward(key, payload, encoding)
            except Exception as exc:  # a payload or SDK error must never end the forwarder
                self.rejects.reject(key, f"{type(exc).__name__}: {exc}")
        if self.now_ns != before and self._on_time is not None:
            self._on_time(self.now_ns)
        return n

    def forward(self, key: str, payload: bytes, encoding: str, log_time: int | None = None) -> None:
        """Log one bus payload on its channel (and its derived channel). ``log_time``: the stamp if known."""
        try:
            ch = self.advertise(key, encoding)
        except ValueError as exc:
            self.rejects.reject(key, str(exc))
            return
        if ch is None:
            self.counters["not_shown"] += 1
            return
        busmod.check_bounds(payload)
        if log_time is None:
            header = fast_header(payload)
            log_time = header[0] if header else self.now_ns
        if log_time > self.now_ns:
            self.now_ns = log_time
        ch.log(payload, log_time=log_time)
        self.counters["forwarded"] += 1
        topic = keys.topic_for_key(key)
        if topic in _DERIVED:
            self._derive(topic, key, payload, encoding, log_time)

    def _derive(self, topic: keys.Topic, key: str, payload: bytes, encoding: str, log_time: int) -> None:
        try:
            msg = busmod.decode(topic.model, payload, encoding)
        except ValueError as exc:
            self.rejects.reject(key, str(exc))
            return
        _schema, fn, dtopic = _DERIVED[topic]
        data = fn(msg, key)
        if data is None:
            return
        name = dtopic(key)
        self._derived[name].log(data, log_time=log_time)
        self._last_derived[name] = (data, log_time)
        self.counters["derived"] += 1

    def resend(self, topic: str) -> None:
        """Log the last derived message of ``topic`` again (a client that subscribes late gets the scene)."""
        last = self._last_derived.get(topic)
        ch = self._derived.get(topic)
        if last is not None and ch is not None:
            ch.log(last[0], log_time=last[1])

    @property
    def queued(self) -> int:
        return len(self._q)

