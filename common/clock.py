"""Time for control logic: the wall clock on the robot, the simulator's clock on one host.

Services never call ``time.time()`` for control logic; they ask their :class:`Clock`. The
simulator's clock follows ``hpr/<robot>/sim/clock`` (docs/sim.md, "Lockstep protocol"), so a lockstep run
faster than real time looks like real time to every service.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

NS_PER_S = 1_000_000_000


class Clock(Protocol):
    def now_ns(self) -> int: ...

    @property
    def simulated(self) -> bool: ...


class WallClock:
    """System time in ns since the epoch."""

    simulated = False
    # time.time_ns itself, not a method around it: every stamp and every received sample's check reads it,
    # and a Python frame per call costs more than the call after a sleep (docs/performance.md)
    now_ns = staticmethod(time.time_ns)


# The simulator stamps step k with k·Δ from 0 (or from a resumed snapshot's step), so a first stamp
# beyond a year of simulated time is forged; later ticks advance by one sim/clock period (≤ 10 s,
# services/sim/config.py clock_period_s), so a jump of more than a minute is forged too.
MAX_FIRST_STAMP_NS = 365 * 24 * 3600 * NS_PER_S
MAX_JUMP_NS = 60 * NS_PER_S


class SimClock:
    """Time as last published on ``sim/clock`` (0 before the first tick); never runs backwards.

    Only the simulator may publish ``sim/clock`` (access control, docs/security.md); as a second
    line, an implausible tick — a first one past :data:`MAX_FIRST_STAMP_NS` or a jump of more than
    :data:`MAX_JUMP_NS` — is counted in ``rejected`` and never adopted.

    Two readings: :meth:`now_ns`, the service's time, moves only on the service loop as it takes a
    simulator-stamped sample (:meth:`tick` for ``sim/clock``, :meth:`update` for data), so a
    service's outputs depend on the order of its inputs and never on when they arrived;
    :meth:`horizon_ns`, the reference of the bus's future-stamp check, is the newest ``sim/clock``
    *received* (:meth:`seen`, on Zenoh's threads), so a service whose loop lags the simulator still
    accepts the samples queued for it. Only ``sim/clock`` moves the horizon: a data sample moves the
    service's time at most ``max_lead_ns`` past it, so a publisher of data keys cannot drag time
    forward (docs/security.md, "Time").
    """

    simulated = True

    def __init__(self, max_first_ns: int = MAX_FIRST_STAMP_NS, max_jump_ns: int = MAX_JUMP_NS,
                 max_lead_ns: int = NS_PER_S) -> None:
        self._ns = 0
        self._step = -1
        self._clock_ns = 0  # newest sim/clock handled on the loop
        self._horizon = 0  # newest sim/clock received
        self._lock = threading.Lock()
        self._max_first_ns = max_first_ns
        self._max_jump_ns = max_jump_ns
        self._max_lead_ns = max_lead_ns  # the bus's future margin (bus.future_margin_s)
        self.ticks = 0
        self.rejected = 0

    def tick(self, stamp_ns: int, step: int = -1) -> bool:
        """A ``sim/clock`` sample: advance to ``stamp_ns``; False if it was rejected as implausible."""
        with self._lock:
            limit = self._max_first_ns if self._clock_ns == 0 else self._clock_ns + self._max_jump_ns
            if stamp_ns > limit:
                self.rejected += 1
                return False
            self._clock_ns = max(self._clock_ns, stamp_ns)
            if stamp_ns >= self._ns:
                self._ns = stamp_ns
                self._step = step
            self.ticks += 1
            return True

    def update(self, stamp_ns: int) -> None:
        """A simulator-stamped data sample: time reaches its stamp, but never more than the lead past
        the newest ``sim/clock`` (before the first tick: past 0)."""
        with self._lock:
            t = min(stamp_ns, max(self._horizon, self._clock_ns) + self._max_lead_ns)
            if t > self._ns:
                self._ns = t

    def seen(self, stamp_ns: int) -> None:
        """A ``sim/clock`` sample was received (bounded like :meth:`tick`)."""
        with self._lock:
            limit = self._max_first_ns if self._horizon == 0 else self._horizon + self._max_jump_ns
            if self._horizon < stamp_ns <= limit:
                self._horizon = stamp_ns

    def now_ns(self) -> int:
        return self._ns

    def horizon_ns(self) -> int:
        h = self._horizon
        return h if h > self._clock_ns else self._clock_ns

    @property
    def step(self) -> int:
        return self._step


def seconds(ns: int) -> float:
    return ns / NS_PER_S
