"""One computation of a run: the bus messages a run summary reads, folded in one order (pure).

`hpr up`'s monitor (live, services/stack/up.py) and `hpr report` (a recording, services/recorder/report.py)
both feed a :class:`RunFold`, which folds every message into a :class:`~services.stack.summary.MissionSummary`
in the order of its ``stamp`` (mission time), ties broken by :data:`RANK` and then by arrival — never by
when it happened to arrive from the network. So the same messages give the same figures to the last digit,
whoever received them.

A message is held until every stream it waits for has reached its stamp (the watermark), then folded:
the gating streams (:data:`GATING`, the periodic ones: motion/state, power/state, io/power and each pack's
collapse key) named up front (:func:`gating_keys`), so the first seconds wait for a slow starter too; a
stream silent for :data:`SILENT_S` of mission time while the others go on is no longer waited for (a
crashed service must not hold the run). power/events are sporadic and only follow. A message older than
what was already folded when it arrives is folded at once and counted in ``late``. The run ends at a
mission time (:meth:`end_at`, or the first motion/state that reaches the goal): what is stamped after it
is left out — a recording's tail after the mission too.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from typing import Any

from common import keys
from common import messages as m
from services.stack.summary import MissionSummary

# Fold order among equal stamps: the robot's motion first, then the power manager's accounts (SOC, relays),
# the 100 Hz samples, the detector's windows, and the events they explain.
RANK = {keys.MOTION_STATE: 0, keys.POWER_STATE: 1, keys.POWER: 2, keys.COLLAPSE: 3, keys.POWER_EVENTS: 4}
TOPICS = tuple(RANK)
GATING = (keys.MOTION_STATE, keys.POWER_STATE, keys.POWER, keys.COLLAPSE)  # periodic: the watermark waits for them
# A gating stream this far behind the newest stamp is not waited for: 2.5× the slowest period, the
# collapse detector's window of 199 samples at 100 Hz (1.99 s; services/collapse_detector/detect.py).
SILENT_S = 5.0


def clock_origin_ns(c: m.Clock) -> int:
    """The stamp of the simulator's step 0 from any of its ticks (stamp k·Δ, services/sim/service.py): where
    `hpr up --duration` and `hpr report --until` count mission time from, whichever tick a receiver saw first."""
    return c.stamp - c.step * round(c.dt_s * 1e9)


def gating_keys(robot: str) -> list[str]:
    """The concrete keys of :data:`GATING` for ``robot`` (a pack's collapse key each)."""
    return [k for t in GATING for k in ([t.key(robot, pack=p) for p in m.PACKS] if "{pack}" in t.suffix
                                         else [t.key(robot)])]


class RunFold:
    """Messages in, in any interleaving of their streams; :attr:`summary` folded in stamp order."""

    def __init__(self, expect: list[str], summary: MissionSummary | None = None) -> None:
        self.summary = summary or MissionSummary()
        s = self.summary
        self._fold: dict[keys.Topic, Callable[[Any], None]] = {
            keys.MOTION_STATE: s.on_motion, keys.POWER_STATE: s.on_power_state, keys.POWER: s.on_power_sample,
            keys.COLLAPSE: s.on_collapse, keys.POWER_EVENTS: s.on_event}
        self._heap: list[tuple[int, int, int, keys.Topic, Any]] = []
        self._count = itertools.count()
        self._latest: dict[str, int] = dict.fromkeys(expect, -1)  # newest stamp per gating key waited for
        self._newest = -1  # newest stamp of any message
        self.folded_ns = -1  # stamp of the newest message folded
        self.end_ns: int | None = None
        self.cap_ns: int | None = None  # known ahead: the run ends here at the latest (`hpr up --duration`)
        self.late = 0

    def add(self, topic: keys.Topic, key: str, msg: m.Message) -> None:
        """One message of ``topic`` on bus key ``key``, as it arrived."""
        self._newest = max(self._newest, msg.stamp)
        if topic in GATING and key in self._latest:  # past the end too: it tells the stream has passed it
            self._latest[key] = max(self._latest[key], msg.stamp)
        last = min(t for t in (self.end_ns, self.cap_ns, msg.stamp) if t is not None)
        if msg.stamp > last:  # after the run's end (or its duration)
            return
        if msg.stamp < self.folded_ns:
            self.late += 1
            self._fold[topic](msg)
        else:
            heapq.heappush(self._heap, (msg.stamp, RANK[topic], next(self._count), topic, msg))
        if topic is keys.MOTION_STATE and msg.goal_reached:  # type: ignore[attr-defined]
            self.end_at(msg.stamp)
        self._release(self.watermark())

    def watermark(self) -> int:
        """The stamp every gating stream waited for has reached (silent ones left out)."""
        silent = self._newest - round(SILENT_S * 1e9)
        return min((t for t in self._latest.values() if t >= silent), default=self._newest)

    def end_at(self, end_ns: int) -> None:
        """The run ends at ``end_ns`` (the first end wins): later messages are dropped."""
        if self.end_ns is None:
            self.end_ns = end_ns
            self._heap = [e for e in self._heap if e[0] <= end_ns]
            heapq.heapify(self._heap)

    def cap(self, ns: int) -> None:
        """Nothing stamped after ``ns`` is folded: the run will end there at the latest (its duration), so
        what arrives past it before the end is declared is held out too."""
        self.cap_ns = ns if self.cap_ns is None else min(self.cap_ns, ns)
        self._heap = [e for e in self._heap if e[0] <= ns]
        heapq.heapify(self._heap)

    def reached_end(self) -> bool:
        """The end is known and every gating stream has passed it: nothing folded will change."""
        return self.end_ns is not None and self.watermark() >= self.end_ns

    def finish(self) -> MissionSummary:
        """Fold everything still held (up to the end) and return the summary."""
        self._release(None)
        return self.summary

    def _release(self, upto: int | None) -> None:
        limit = upto if self.end_ns is None or upto is None else min(upto, self.end_ns)
        heap = self._heap
        while heap and (limit is None or heap[0][0] <= limit):
            stamp, _rank, _n, topic, msg = heapq.heappop(heap)
            if self.end_ns is not None and stamp > self.end_ns:
                continue
            self.folded_ns = max(self.folded_ns, stamp)
            self._fold[topic](msg)


def fold_recording(items, robot: str, end_ns: int | None = None, origin_ns: int | None = None) -> RunFold:
    """A finished :class:`RunFold` of one robot's messages from ``(key, decoded JSON object)`` pairs in file order
    (the gating streams: those of :func:`gating_keys` the recording holds)."""
    items = list(items)
    present = {key for key, _ in items}
    fold = RunFold([k for k in gating_keys(robot) if k in present])
    if end_ns is not None:  # `hpr up --duration`: the run ended there
        fold.end_at(end_ns)
    if origin_ns is not None:  # a simulated run: mission time from step 0, as the live monitor counts it
        fold.summary.set_origin(origin_ns)
    for key, obj in items:
        topic = keys.topic_for_key(key)
        if topic not in RANK or key.split("/")[1] != robot:
            continue
        try:
            msg = topic.model.model_validate(obj)
        except ValueError:  # pydantic's ValidationError: a foreign payload is no part of the run
            continue
        fold.add(topic, key, msg)
    fold.finish()
    return fold
