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

    def now_ns(self) -> int:
        return time.time_ns()


class SimClock:
    """Time as last published on ``sim/clock`` (0 before the first tick); never runs backwards."""

    simulated = True

    def __init__(self) -> None:
        self._ns = 0
        self._step = -1
        self._lock = threading.Lock()
        self.ticks = 0

    def update(self, stamp_ns: int, step: int = -1) -> None:
        with self._lock:
            if stamp_ns >= self._ns:
                self._ns = stamp_ns
                self._step = step
            self.ticks += 1

    def now_ns(self) -> int:
        return self._ns

    @property
    def step(self) -> int:
        return self._step


def seconds(ns: int) -> float:
    return ns / NS_PER_S
