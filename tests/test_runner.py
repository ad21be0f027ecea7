"""The runner's threading model, queryables, events and declarations, on a real loopback Zenoh network.

The service runs in a thread of this process (``run`` skips signal handling off the main thread);
its queries come from a separate session, its reader reads a real pipe.
"""

from __future__ import annotations

import json
import logging
import os
import select
import threading
import time

import pytest
import zenoh

from common import bus, keys
from common import config as cfgmod
from common.clock import SimClock
from common.messages import EnuPosition, Event, MotorCommand, WheelSpeeds
from common.runner import Member, QueryRefused, Request, ServiceContext, ServiceDef, ServiceError, run, run_together
from tests.conftest import ROOT, wait_until

ROBOT = "rt1"
ECHO = keys.Query("runner_test", "echo", '{"n": <int>} or "refuse" or "crash"')


class Probe:
    """A service that records on which thread each of its handlers ran, whether two ever overlapped,
    and what it saw."""

    def __init__(self) -> None:
        self.threads: dict[str, set[int]] = {}
        self.active = 0
        self.overlaps = 0
        self.seqs: list[int] = []
        self.order: list[tuple[str, int]] = []
        self.read: list[bytes] = []
        self.ctx: ServiceContext | None = None
        self.loop_thread = 0
        self.rfd, self.wfd = os.pipe()

    def saw(self, what: str) -> None:
        """Called first in every handler: notes the thread, and lets any other thread run meanwhile."""
        self.threads.setdefault(what, set()).add(threading.get_ident())
        if self.active:
            self.overlaps += 1
        self.active += 1
        time.sleep(0)  # gives up the GIL: a handler on another thread would run now if it could
        self.active -= 1

    def read_pipe(self, stop: threading.Event) -> bytes | None:
        ready, _, _ = select.select([self.rfd], [], [], 0.05)
        return os.read(self.rfd, 4096) if ready else None

    def main(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.loop_thread = threading.get_ident()
        cmd = ctx.publisher(keys.MOTOR_CMD)

        def on_wheels(msg: WheelSpeeds, _key: str) -> None:
            self.saw("subscription")
            self.seqs.append(msg.seq)
            self.order.append(("wheels", msg.stamp))
            cmd.put(MotorCommand(stamp=0, seq=0, left_v=0.0, right_v=0.0, answers_seq=msg.seq))

        def on_echo(q: Request) -> dict:
            self.saw("queryable")
            if q.text == "refuse":
                raise QueryRefused("refused on purpose")
            if q.text == "crash":
                raise RuntimeError("handler bug")
            return {"n": json.loads(q.payload)["n"] + 1}

        def on_read(data: bytes) -> None:
            self.saw("reader")
            self.read.append(data)
            ctx.event("read", f"{len(data)} bytes", n=len(data), skipped=None)

        def on_enu(msg: EnuPosition, _key: str) -> None:
            self.saw("subscription")
            self.order.append(("enu", msg.stamp))

        ctx.subscribe(keys.WHEELS, on_wheels)
        ctx.subscribe(keys.GPS_ENU, on_enu)
        ctx.queryable(ECHO, on_echo)
        ctx.reader(self.read_pipe, on_read, name="pipe")
        ctx.every(0.01, lambda: self.saw("timer"), sim_time=False)


@pytest.fixture
def probe(rendezvous):
    p = Probe()
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', f'robot.id="{ROBOT}"'])
    defn = ServiceDef(name="runner_test", main=p.main, reads=(keys.WHEELS, keys.GPS_ENU),
                      writes=(keys.MOTOR_CMD,), serves=(ECHO,), events=keys.POWER_EVENTS)
    th = threading.Thread(target=run, args=(defn, cfg), daemon=True)
    th.start()
    s = bus.open_session(None, rendezvous)
    assert bus.wait_for_liveliness(s, keys.health_token(ROBOT, "runner_test"), 10)
    yield p, s
    p.ctx.stop()
    th.join(10)
    assert not th.is_alive(), "the service did not stop (reader not joined?)"
    s.close()
    os.close(p.rfd)
    os.close(p.wfd)


def ask(s: zenoh.Session, payload: str) -> tuple[bool, dict]:
    replies = list(s.get(ECHO.key(ROBOT), payload=payload.encode(), timeout=5.0))
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return True, json.loads(r.ok.payload.to_bytes())
    return False, json.loads(r.err.payload.to_bytes())


def test_handlers_run_one_at_a_time_in_arrival_order(probe):
    p, s = probe
    b = bus.Bus(s, ROBOT)
    answers: list[int] = []
    b.subscribe(keys.MOTOR_CMD, lambda m, _k: answers.append(m.answers_seq))
    wheels, enu = b.publisher(keys.WHEELS), b.publisher(keys.GPS_ENU)
    for i in range(300):  # as the simulator does each step: the fix, then the wheel sample
        enu.put(EnuPosition(stamp=i + 1, seq=0, e_m=0, n_m=0, u_m=0, valid=True, origin_lat_deg=0, origin_lon_deg=0,
                            origin_alt_m=0))
        wheels.put(WheelSpeeds(stamp=i + 1, seq=i + 1, left_rad_s=0, right_rad_s=0, left_counts=0, right_counts=0,
                               dt_s=0.01))
    os.write(p.wfd, b"abc")
    assert wait_until(lambda: len(p.seqs) == 300 and p.read, 10), (len(p.seqs), p.read)
    assert ask(s, '{"n": 1}') == (True, {"n": 2})
    assert p.seqs == list(range(1, 301)), "one publisher's messages handled out of order"
    assert p.order == [(k, i) for i in range(1, 301) for k in ("enu", "wheels")], "order across keys lost"
    assert wait_until(lambda: len(answers) == 300, 10)
    assert p.overlaps == 0, "two handlers ran at once"
    assert set(p.threads) == {"subscription", "queryable", "reader", "timer"}
    assert p.threads["timer"] == {p.loop_thread}
    assert p.read == [b"abc"]
    # a sample that arrives when nothing else runs is handled where it arrives, without a hand-over to the
    # loop: one at a time, each waited for (a burst may find the loop busy with the one before, or the timer)
    for i in range(301, 331):
        n = len(p.seqs)
        wheels.put(WheelSpeeds(stamp=i, seq=i, left_rad_s=0, right_rad_s=0, left_counts=0, right_counts=0, dt_s=0.01))
        assert wait_until(lambda n=n: len(p.seqs) > n, 10)
        if p.threads["subscription"] - {p.loop_thread}:
            break
    assert p.threads["subscription"] - {p.loop_thread}, "every sample went through the loop's queue"


def test_query_errors_are_replies_and_the_loop_carries_on(probe):
    p, s = probe
    assert ask(s, "refuse") == (False, {"error": "refused on purpose"})
    ok, err = ask(s, "crash")
    assert not ok and "RuntimeError: handler bug" in err["error"] and err["error"].startswith("runner_test:")
    ok, err = ask(s, "not json")  # a JSONDecodeError inside the handler
    assert not ok and "JSONDecodeError" in err["error"]
    assert ask(s, '{"n": 41}') == (True, {"n": 42})
    assert p.ctx.counters["query_errors"] == 2 and p.ctx.counters["queries"] == 4


def test_event_goes_to_the_declared_events_topic_without_non_scalars(probe):
    p, s = probe
    got: list[Event] = []
    bus.Bus(s, ROBOT).subscribe(keys.POWER_EVENTS, lambda m, _k: got.append(m))
    # the event subscriber must be linked before the service publishes: write until one arrives
    assert wait_until(lambda: got or os.write(p.wfd, b"xy") and False, 10, period=0.1)
    ev = got[0]
    assert (ev.service, ev.kind, ev.data) == ("runner_test", "read", {"n": ev.data["n"]})


def test_undeclared_topic_is_refused(rendezvous):
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', f'robot.id="{ROBOT}"'])

    def main(ctx: ServiceContext) -> None:
        ctx.subscribe(keys.POWER, lambda m, _k: None)

    with pytest.raises(ServiceError, match="read io/power is not declared"):
        run(ServiceDef(name="undeclared", main=main, reads=(keys.WHEELS,)), cfg)


def test_graph_doc_is_in_step_with_the_service_declarations():
    from common.docs import render_graph

    text = render_graph()
    assert (ROOT / "docs" / "graph.md").read_text() == text, "regenerate: python -m common.docs graph > docs/graph.md"
    # independent truth: the hardware keys' producers are the driver on the robot and the simulator on a host
    assert "| `hpr/<robot>/io/wheels` | WheelSpeeds | `io_bridge`, `sim` | `motion` |" in text
    assert "| `hpr/<robot>/power_manager/cmd` | `power_manager` |" in text


def test_reader_errors_are_counted_and_a_fatal_one_stops_the_service(rendezvous):
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', f'robot.id="{ROBOT}"'])
    calls = {"n": 0}
    seen: list[int] = []
    ctx_box: list[ServiceContext] = []

    def read(stop: threading.Event) -> int:
        calls["n"] += 1
        if calls["n"] == 1:
            raise OSError("transient read error")
        if calls["n"] <= 3:
            return calls["n"]
        raise ServiceError("device /dev/x vanished for good")

    def main(ctx: ServiceContext) -> None:
        ctx_box.append(ctx)
        ctx.reader(read, seen.append, name="dev")

    with pytest.raises(ServiceError, match="device /dev/x vanished for good"):
        run(ServiceDef(name="fatal_reader", main=main), cfg)
    assert seen == [2, 3] and ctx_box[0].counters["reader_errors"] == 1


def test_after_runs_once_on_the_loop_after_its_delay(rendezvous):
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', f'robot.id="{ROBOT}"'])
    fired: list[tuple[float, int]] = []
    loop: list[int] = []

    def main(ctx: ServiceContext) -> None:
        loop.append(threading.get_ident())
        t0 = time.monotonic()

        def once() -> None:
            fired.append((time.monotonic() - t0, threading.get_ident()))
            ctx.after(0.05, ctx.stop)  # scheduled from inside a timer

        ctx.after(0.2, once)

    assert run(ServiceDef(name="after_test", main=main), cfg) == 0
    assert len(fired) == 1 and fired[0][0] >= 0.2 and fired[0][1] == loop[0]


def test_simulated_time_timers_fire_at_their_step_whatever_the_pace():
    """A timer of period p fires at the multiples of p, right after the handler whose sample reached one
    (once if several were skipped): what it sees depends on the order of the inputs, not their arrival."""
    clock = SimClock()
    ctx = ServiceContext(name="sim_timers", robot_config=cfgmod.RobotConfig(), config=None, bus=None,  # type: ignore[arg-type]
                         clock=clock, log=logging.getLogger("test"))
    fired: list[tuple[int, int]] = []
    handled: list[int] = []
    ctx.every(0.1, lambda: fired.append((clock.now_ns() // MS, len(handled))))
    ctx.every(0.05, lambda: fired.append((-(clock.now_ns() // MS), len(handled))), sim_time=True)
    stamps = [*range(10, 130, 10), 330, 340]  # 10 ms steps, then a jump over two 100 ms boundaries

    def take(stamp: int) -> None:
        clock.update(stamp * MS)
        handled.append(stamp)

    for stamp in stamps:
        ctx.call_soon(lambda s=stamp: take(s))
    ctx.call_soon(ctx.stop)
    ctx.spin()
    assert handled == stamps
    # (time in ms, samples handled when it fired); the 50 ms timer is recorded negated
    assert fired == [(-50, 5), (100, 10), (-100, 10), (330, 13), (-330, 13)]


MS = 1_000_000


def test_services_together_share_one_session_and_stop_together(rendezvous):
    """Two services in one process (``run_together``): a sample one publishes is handled by the other
    inside the publishing call (no thread hand-over), the other's answers still reach the network, and
    one failing stops both, its error raised out of the group (``hpr run`` prints it, exits with its code)."""
    cfg = cfgmod.load(None, [f'bus.rendezvous="{rendezvous}"', f'robot.id="{ROBOT}"'])
    talker_threads: set[int] = set()
    listener_threads: set[int] = set()
    seqs: list[int] = []

    def talker(ctx: ServiceContext) -> None:
        wheels = ctx.publisher(keys.WHEELS)

        def tick() -> None:
            talker_threads.add(threading.get_ident())
            n = len(seqs) + 1
            wheels.put(WheelSpeeds(stamp=n, seq=n, left_rad_s=0, right_rad_s=0, left_counts=0, right_counts=0,
                                   dt_s=0.01))
        ctx.every(0.01, tick, sim_time=False)

    def listener(ctx: ServiceContext) -> None:
        cmd = ctx.publisher(keys.MOTOR_CMD)

        def on_wheels(msg: WheelSpeeds, _key: str) -> None:
            listener_threads.add(threading.get_ident())
            seqs.append(msg.seq)
            cmd.put(MotorCommand(stamp=msg.stamp, seq=0, left_v=0.0, right_v=0.0, answers_seq=msg.seq))
            if len(seqs) == 200:
                raise ServiceError("enough samples", exit_code=3)
        ctx.subscribe(keys.WHEELS, on_wheels)

    members = [Member(ServiceDef(name="listener_test", main=listener, reads=(keys.WHEELS,),
                                 writes=(keys.MOTOR_CMD,)), cfg),
               Member(ServiceDef(name="talker_test", main=talker, writes=(keys.WHEELS,)), cfg)]
    s = bus.open_session(None, rendezvous)
    answers: list[int] = []
    bus.Bus(s, ROBOT).subscribe(keys.MOTOR_CMD, lambda m, _k: answers.append(m.answers_seq))
    result: list[BaseException] = []

    def group() -> None:
        try:
            run_together(members)
        except ServiceError as exc:
            result.append(exc)
    th = threading.Thread(target=group, daemon=True)
    th.start()
    try:
        for name in ("listener_test", "talker_test"):
            assert bus.wait_for_liveliness(s, keys.health_token(ROBOT, name), 10), name
        th.join(30)
        assert not th.is_alive(), "the group did not stop when one member failed"
        assert [(str(e), e.exit_code) for e in result] == [("enough samples", 3)]
        assert seqs == list(range(1, 201)), "the one publisher's samples out of order or lost"
        assert listener_threads == talker_threads, "a local sample was handed over to another thread"
        assert wait_until(lambda: len(answers) >= 100, 5), len(answers)  # linked late: the first may be missed
        assert answers == list(range(answers[0], answers[0] + len(answers)))
        assert not bus.live_tokens(s, keys.health_token(ROBOT, "talker_test"), 0.5), "token left behind"
    finally:
        s.close()
