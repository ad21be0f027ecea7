"""Service runner: session, liveliness, 1 Hz diagnostics, one event loop, clean close.

A service is a :class:`ServiceDef` whose ``main(ctx)`` wires handlers and timers onto a
:class:`ServiceContext` and returns. The runner then spins one loop in the main thread: every
subscribed message is handed over from the Zenoh thread through a queue, so service logic is
single-threaded and needs no locks. SIGTERM/SIGINT stop the loop; the session is always closed
explicitly (zenoh-python can hang at exit otherwise).
"""

from __future__ import annotations

import argparse
import logging
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from common import bus as busmod
from common import config as cfgmod
from common import keys
from common.clock import Clock, SimClock, WallClock
from common.messages import Diagnostics, Event

log = logging.getLogger("hpr.runner")

DIAG_PERIOD_S = 1.0
DUPLICATE_CHECK_S = 0.5  # a live twin's token reaches a new peer within ~0.1 s of linking (common/bus.py live_tokens)
_STOP = object()
# Under the simulator these are stamped with simulated time by the clock source itself, so each one
# advances a SimClock as sim/clock does (sim/clock then need not tick every step).
CLOCK_SOURCE_TOPICS = (keys.SIM_CLOCK, keys.WHEELS, keys.POWER, keys.RELAYS, keys.GPS_FIX, keys.GPS_ENU,
                       keys.GPS_HEADING)


class ServiceError(Exception):
    """A fatal condition (device missing, bad input file…): one clear line, non-zero exit."""


@dataclass
class ServiceDef:
    """What a service package exposes as ``SERVICE`` in its ``service.py``."""

    name: str
    main: Callable[[ServiceContext], None]
    config_model: type[BaseModel] | None = None
    description: str = ""
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None
    # Applies parsed CLI flags to the validated config section; returns the new section.
    apply_arguments: Callable[[Any, argparse.Namespace], Any] | None = None


@dataclass
class _Timer:
    period_ns: int
    fn: Callable[[], Any]
    sim_time: bool
    next_ns: int = 0


@dataclass
class RateMeter:
    count: int = 0
    _last_count: int = 0
    hz: float = 0.0

    def tick(self, n: int = 1) -> None:
        self.count += n


@dataclass
class ServiceContext:
    """Everything a service's ``main`` may use; nothing else touches Zenoh."""

    name: str
    robot_config: cfgmod.RobotConfig
    config: Any
    bus: busmod.Bus
    clock: Clock
    log: logging.Logger
    counters: Counter = field(default_factory=Counter)
    state: str = "starting"
    message: str = ""
    _queue: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)
    _timers: list[_Timer] = field(default_factory=list)
    _rates: dict[str, RateMeter] = field(default_factory=dict)
    _on_close: list[Callable[[], Any]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _events_pub: Any = None
    exit_code: int = 0

    @property
    def robot(self) -> str:
        return self.bus.robot

    @property
    def session(self):
        return self.bus.session

    # --- wiring -------------------------------------------------------------------------
    def subscribe(self, topic: keys.Topic, handler: Callable[[Any, str], Any], *, inline: bool = False,
                  robot: str | None = None, **params: str) -> busmod.Subscription:
        """Call ``handler(msg, key)`` in the service loop (or in Zenoh's thread if ``inline``)."""
        meter = self.rate(topic.suffix)
        sim_clock = self.clock if isinstance(self.clock, SimClock) and topic in CLOCK_SOURCE_TOPICS else None

        if sim_clock is not None:  # stamped by the simulator: its time has reached this stamp
            user_handler = handler

            def handler(msg: Any, key: str) -> None:  # the clock moves as the service takes the sample
                sim_clock.update(msg.stamp)
                user_handler(msg, key)

        def deliver(msg: Any, key: str) -> None:
            meter.tick()
            if inline:
                handler(msg, key)
            else:
                self._queue.put((handler, msg, key))

        return self.bus.subscribe(topic, deliver, robot=robot, **params)

    def publisher(self, topic: keys.Topic, **params: str) -> busmod.Publisher:
        return self.bus.publisher(topic, **params)

    def every(self, period_s: float, fn: Callable[[], Any], *, sim_time: bool = True) -> None:
        """Run ``fn`` every ``period_s`` on the service clock (wall time if ``sim_time`` is False)."""
        self._timers.append(_Timer(int(period_s * 1e9), fn, sim_time and self.clock.simulated))

    def call_soon(self, fn: Callable[[], Any]) -> None:
        """Run ``fn`` in the service loop (thread-safe)."""
        self._queue.put((lambda _m, _k: fn(), None, ""))

    def on_close(self, fn: Callable[[], Any]) -> None:
        self._on_close.append(fn)

    def rate(self, name: str) -> RateMeter:
        return self._rates.setdefault(name, RateMeter())

    def event(self, kind: str, text: str, level: str = "info", **data: Any) -> None:
        """Publish on ``<service>/events`` and log it."""
        getattr(self.log, "warning" if level == "warning" else "error" if level == "error" else "info")(
            "%s: %s", kind, text)
        if self._events_pub is not None:
            self._events_pub.put(Event(stamp=0, seq=0, service=self.name, level=level, kind=kind,
                                       text=text[:1000], data=data))

    def stop(self, exit_code: int = 0) -> None:
        self.exit_code = exit_code
        self._stop.set()
        self._queue.put(_STOP)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # --- loop ---------------------------------------------------------------------------
    def _run_timers(self, wall_ns: int) -> float:
        """Fire due timers; return seconds until the next wall-clock deadline (≤ 0.05 s)."""
        sim_ns = self.clock.now_ns()
        wait = 0.05
        for t in self._timers:
            now = sim_ns if t.sim_time else wall_ns
            if t.sim_time and now == 0:
                continue  # simulator clock not started yet
            if t.next_ns == 0:
                t.next_ns = now + t.period_ns
            elif now >= t.next_ns:
                t.next_ns += t.period_ns
                if t.next_ns <= now:  # fell behind: skip, don't burst
                    t.next_ns = now + t.period_ns
                self._safe(t.fn)
            if not t.sim_time:
                wait = min(wait, max(0.0, (t.next_ns - wall_ns) / 1e9))
        return wait

    def _safe(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except ServiceError:
            raise
        except Exception:
            self.counters["handler_errors"] += 1
            self.log.exception("handler failed")

    def spin(self) -> None:
        wait = 0.0
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=wait)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                handler, msg, key = item
                self._safe(handler, msg, key)
            wait = self._run_timers(time.time_ns())
            if not self._queue.empty():
                wait = 0.0


def diagnostics_message(ctx: ServiceContext, started: float, period_s: float) -> Diagnostics:
    for meter in ctx._rates.values():
        meter.hz = (meter.count - meter._last_count) / period_s
        meter._last_count = meter.count
    counters = dict(ctx.counters)
    counters["rejected"] = ctx.bus.rejects.total
    for key, n in ctx.bus.rejects.snapshot().items():
        counters["rejected:" + key.split("/", 2)[-1]] = n
    state = ctx.state if ctx.state in ("starting", "ok", "degraded", "stale", "error", "stopping") else "ok"
    if ctx.bus.rejects.new_since_last_call() and state == "ok":  # inputs rejected in this period
        state = "degraded"
    return Diagnostics(stamp=0, seq=0, service=ctx.name, state=state,
        uptime_s=time.monotonic() - started, rates_hz={k: m.hz for k, m in ctx._rates.items()},
        counters=counters, message=ctx.message[:500])


def run(defn: ServiceDef, robot_config: cfgmod.RobotConfig, section: Any = None,
        zenoh_config: str | None = None) -> int:
    """Run a service until SIGTERM/SIGINT or ``ctx.stop()``; returns the exit code."""
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {defn.name} %(levelname)s %(message)s")
    if section is None and defn.config_model is not None:
        section = robot_config.section(defn.name, defn.config_model)
    clock: Clock = SimClock() if robot_config.bus.clock == "sim" else WallClock()
    zconf = zenoh_config or (str(robot_config.bus.zenoh_config) if robot_config.bus.zenoh_config else None)
    try:
        session = busmod.open_session(zconf, robot_config.bus.rendezvous, identity=defn.name)
    except (FileNotFoundError, ValueError) as exc:
        raise ServiceError(str(exc)) from None
    bus = busmod.Bus(session, robot_config.robot.id, clock.now_ns, future_margin_s=robot_config.bus.future_margin_s)
    ctx = ServiceContext(name=defn.name, robot_config=robot_config, config=section, bus=bus, clock=clock,
                         log=logging.getLogger(f"hpr.{defn.name}"))
    token = None
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        if threading.current_thread() is threading.main_thread():
            for s in previous:
                signal.signal(s, lambda *_: ctx.stop())
        if isinstance(clock, SimClock):
            sim_clock = clock
            bus.subscribe(keys.SIM_CLOCK, lambda msg, _k: sim_clock.update(msg.stamp, msg.step))
        ctx._events_pub = bus.publisher(keys.EVENTS, service=defn.name)
        diag_pub = bus.publisher(keys.DIAGNOSTICS, service=defn.name)
        started = time.monotonic()
        if busmod.live_tokens(session, keys.health_token(bus.robot, defn.name), DUPLICATE_CHECK_S):
            raise ServiceError(f"{defn.name} of robot {bus.robot} is already running on this bus; not starting another")
        defn.main(ctx)
        if ctx.state == "starting":
            ctx.state = "ok"
        token = session.liveliness().declare_token(keys.health_token(bus.robot, defn.name))
        ctx.every(DIAG_PERIOD_S, lambda: diag_pub.put(diagnostics_message(ctx, started, DIAG_PERIOD_S)),
                  sim_time=False)
        ctx.spin()
        ctx.state = "stopping"
    finally:
        for fn in reversed(ctx._on_close):
            try:
                fn()
            except Exception:
                log.exception("close hook failed")
        if token is not None:
            token.undeclare()
        bus.close()
        session.close()
        if threading.current_thread() is threading.main_thread():
            for s, h in previous.items():
                signal.signal(s, h)
    return ctx.exit_code


def fail(prog: str, exc: BaseException) -> int:
    """Print the one-line fatal error and return the exit code."""
    print(f"{prog}: error: {exc}", file=sys.stderr)
    return 2
