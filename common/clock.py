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
    line, an implausible stamp — a first one past :data:`MAX_FIRST_STAMP_NS` or a jump of more than
    :data:`MAX_JUMP_NS` — is counted in ``rejected`` and never adopted.

    Two readings: :meth:`now_ns`, the service's time, moves only on the service loop as it takes a
    simulator-stamped sample (:meth:`update`), so a service's outputs depend on the order of its
    inputs and never on when they arrived; :meth:`horizon_ns` is the newest simulated time *received*
    (:meth:`seen`, on Zenoh's threads), the reference for the bus's future-stamp check, so a service
    whose loop lags the simulator still accepts the samples queued for it.
    """

    simulated = True

    def __init__(self, max_first_ns: int = MAX_FIRST_STAMP_NS, max_jump_ns: int = MAX_JUMP_NS) -> None:
        self._ns = 0
        self._step = -1
        self._horizon = 0
        self._lock = threading.Lock()
        self._max_first_ns = max_first_ns
        self._max_jump_ns = max_jump_ns
        self.ticks = 0
        self.rejected = 0

    def update(self, stamp_ns: int, step: int = -1) -> bool:
        """Advance to ``stamp_ns``; False if it was rejected as implausible."""
        with self._lock:
            limit = self._max_first_ns if self._ns == 0 else self._ns + self._max_jump_ns
            if stamp_ns > limit:
                self.rejected += 1
                return False
            if stamp_ns >= self._ns:
                self._ns = stamp_ns
                self._step = step
            self.ticks += 1
            return True

    def seen(self, stamp_ns: int) -> None:
        """A simulator-stamped sample (already bounded by the future-stamp check) was received."""
        with self._lock:
            limit = self._max_first_ns if self._horizon == 0 else self._horizon + self._max_jump_ns
            if self._horizon < stamp_ns <= limit:
                self._horizon = stamp_ns

    def now_ns(self) -> int:
        return self._ns

    def horizon_ns(self) -> int:
        h = self._horizon
        return h if h > self._ns else self._ns

    @property
    def step(self) -> int:
        return self._step


def seconds(ns: int) -> float:
    return ns / NS_PER_S
