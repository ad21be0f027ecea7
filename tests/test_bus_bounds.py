"""Bounded bus input over real Zenoh: payload size, JSON depth, future stamps, reject bookkeeping."""

from __future__ import annotations

import json
import logging
import time

import zenoh

from common import bus, keys
from common import messages as m
from common.clock import MAX_JUMP_NS, NS_PER_S, SimClock
from tests.conftest import spawn, stop, wait_until

FUTURE = 2**62  # the forged stamp of the abuse report: year 2116


def wheel(stamp: int, i: int = 0) -> m.WheelSpeeds:
    return m.WheelSpeeds(stamp=stamp, seq=i, left_rad_s=10.0, right_rad_s=5.0, left_counts=1, right_counts=1,
                         dt_s=0.01, step=i)


def raw_put(session: zenoh.Session, key: str, payload: bytes, model: type[m.Message]) -> None:
    session.put(key, payload, encoding=bus.encoding_for(model))


def test_bracket_bomb_oversize_and_future_stamp_are_counted_rejects(session):
    b = bus.Bus(session, "bb1")
    got: list[m.WheelSpeeds] = []
    b.subscribe(keys.WHEELS, lambda msg, _k: got.append(msg))
    key = keys.WHEELS.key("bb1")
    raw_put(session, key, b"[" * 200_000, m.WheelSpeeds)                       # RecursionError before
    raw_put(session, key, b'{"stamp": 1, "pad": "' + b"x" * (bus.MAX_PAYLOAD_BYTES + 1) + b'"}', m.WheelSpeeds)
    raw_put(session, key, bus.encode(wheel(FUTURE)), m.WheelSpeeds)            # one forged future stamp
    assert wait_until(lambda: b.rejects.total == 3, 10), b.rejects.snapshot()
    now = time.time_ns()
    raw_put(session, key, bus.encode(wheel(now, 1)), m.WheelSpeeds)            # real samples still flow
    assert wait_until(lambda: len(got) == 1, 10)
    assert got[0].stamp == now and b.rejects.counts[key] == 3
    b.close()


def test_depth_check_skips_brackets_inside_strings():
    text = json.dumps({"stamp": 1, "seq": 0, "service": "x", "level": "info", "kind": "k",
                       "text": "[" * 1000 + "\\\"{" * 100, "data": {}}).encode()
    assert not bus.json_depth_exceeds(text)
    assert bus.json_depth_exceeds(b'{"a":' * (bus.MAX_JSON_DEPTH + 1) + b"1" + b"}" * (bus.MAX_JSON_DEPTH + 1))
    assert not bus.json_depth_exceeds(b'{"a":' * bus.MAX_JSON_DEPTH + b"1" + b"}" * bus.MAX_JSON_DEPTH)
    # a mission at its schema maximum is below both limits
    path = m.MissionPath(stamp=1, seq=0, waypoints=[m.Waypoint(e_m=-1e6, n_m=-1e6)] * 100_000, speed_m_s=1.0)
    payload = bus.encode(path)
    bus.check_bounds(payload)
    assert bus.decode(m.MissionPath, payload, None).waypoints[-1].e_m == -1e6


def test_future_margin_follows_the_receivers_clock(session):
    clock = SimClock()
    b = bus.Bus(session, "bb2", clock.now_ns, future_margin_s=0.5)
    got: list[int] = []
    b.subscribe(keys.WHEELS, lambda msg, _k: got.append(msg.stamp))
    pub = b.publisher(keys.WHEELS)
    time.sleep(0.3)  # local subscriber: no route to wait for, only the declaration
    pub.put(wheel(5 * NS_PER_S))       # the clock has not started: nothing to judge against
    assert wait_until(lambda: got == [5 * NS_PER_S], 5)
    clock.tick(5 * NS_PER_S)
    pub.put(wheel(5 * NS_PER_S + NS_PER_S // 2))          # exactly at the margin: accepted
    pub.put(wheel(5 * NS_PER_S + NS_PER_S // 2 + 1))      # 1 ns beyond: rejected
    pub.put(wheel(FUTURE))
    assert wait_until(lambda: b.rejects.total == 2, 5)
    assert got == [5 * NS_PER_S, 5 * NS_PER_S + NS_PER_S // 2]
    b.close()


def test_sim_clock_refuses_implausible_ticks():
    c = SimClock()
    assert not c.tick(FUTURE) and c.now_ns() == 0 and c.rejected == 1
    assert c.tick(10_000_000, 1) and c.now_ns() == 10_000_000
    assert not c.tick(10_000_000 + MAX_JUMP_NS + 1) and c.now_ns() == 10_000_000
    assert c.tick(10_000_000 + MAX_JUMP_NS) and c.now_ns() == 10_000_000 + MAX_JUMP_NS
    assert c.tick(0) and c.now_ns() == 10_000_000 + MAX_JUMP_NS  # never backwards
    assert c.rejected == 2


def test_data_samples_cannot_drag_the_sim_clock():
    """Only sim/clock moves the horizon; a data stamp moves the service's time at most the lead past it."""
    lead = NS_PER_S
    c = SimClock(max_lead_ns=lead)
    c.update(FUTURE)  # before the first tick: no further than the lead
    assert c.now_ns() == lead and c.horizon_ns() == 0
    c.seen(10 * NS_PER_S)
    assert c.tick(10 * NS_PER_S, 1000) and c.horizon_ns() == 10 * NS_PER_S
    stamp = 10 * NS_PER_S
    for _ in range(100):  # a forger stamping each sample 0.9 s past its previous one
        stamp += 9 * NS_PER_S // 10
        c.update(stamp)
    assert c.now_ns() == 10 * NS_PER_S + lead and c.horizon_ns() == 10 * NS_PER_S
    c.update(10 * NS_PER_S + 5_000_000)  # a genuine sample of the next step: time never runs backwards
    assert c.now_ns() == 10 * NS_PER_S + lead


def test_a_million_distinct_keys_bound_memory_and_log_lines(caplog):
    rc = bus.RejectCounter(max_keys=100, lines_per_s=5)
    caplog.set_level(logging.WARNING, logger="hpr.bus")
    t0 = time.monotonic()
    for i in range(1_000_000):
        rc.reject(f"hpr/r1/collapse/k{i}", "garbage")
    elapsed = time.monotonic() - t0
    counts = rc.snapshot()
    assert len(counts) == 101 and counts[bus.OTHER_KEYS] == 1_000_000 - 100 and rc.total == 1_000_000
    # 5 lines per second at most, whatever the number of keys
    assert rc.logged == len(caplog.records) <= 5 * (int(elapsed) + 2)
    assert rc.new_since_last_call() == 1_000_000 and rc.new_since_last_call() == 0


def test_distinct_key_flood_over_zenoh_stays_bounded(session):
    b = bus.Bus(session, "bb3", rejects=bus.RejectCounter(max_keys=50))
    b.subscribe(keys.COLLAPSE, lambda _m, _k: None)
    for i in range(5000):
        session.put(f"hpr/bb3/collapse/k{i}", b"{not json", encoding=bus.encoding_for(m.CollapseAlarm))
    assert wait_until(lambda: b.rejects.total == 5000, 20), b.rejects.total
    assert len(b.rejects.snapshot()) == 51
    b.close()


def test_runner_reports_degraded_while_rejecting_and_keeps_answering(rendezvous):
    svc = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "bb4"])
    s = bus.open_session(None, rendezvous)
    try:
        assert bus.wait_for_liveliness(s, keys.health_token("bb4", "example"), 20)
        b = bus.Bus(s, "bb4")
        diags: list[m.Diagnostics] = []
        cmds: list[m.MotorCommand] = []
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="example")
        b.subscribe(keys.MOTOR_CMD, lambda msg, _k: cmds.append(msg))
        pub = b.publisher(keys.WHEELS)
        assert wait_until(lambda: any(d.state == "ok" for d in diags), 10)
        n = len(diags)
        stop_at = time.monotonic() + 10
        while time.monotonic() < stop_at and not any(d.state == "degraded" for d in diags[n:]):
            pub.put(wheel(FUTURE))  # rejected on arrival: wall clock + 1 s margin
            time.sleep(0.05)
        bad = [d for d in diags[n:] if d.state == "degraded"]
        assert bad and bad[-1].counters["rejected"] >= 1
        assert not cmds, "a future-stamped sample reached the service"
        pub.put(wheel(time.time_ns(), 7))
        assert wait_until(lambda: any(c.answers_seq == 7 for c in cmds), 10)
        k = len(diags)
        assert wait_until(lambda: any(d.state == "ok" for d in diags[k:]), 10), "never recovered to ok"
        b.close()
    finally:
        s.close()
        stop(svc)


def test_a_second_instance_of_a_service_refuses_to_start(rendezvous):
    first = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "bb5"])
    s = bus.open_session(None, rendezvous)
    try:
        assert bus.wait_for_liveliness(s, keys.health_token("bb5", "example"), 20)
        twin = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--robot", "bb5"])
        out, _ = twin.communicate(timeout=30)
        assert twin.returncode == 1, out  # common.process.EXIT_FAILURE: a twin may be a dead one's token still leaving
        assert "example of robot bb5 is already running on this bus" in out.strip().splitlines()[-1]
        assert first.poll() is None and bus.live_tokens(s, keys.health_token("bb5", "example"), 5)
    finally:
        s.close()
        stop(first)
