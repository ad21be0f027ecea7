"""Bounded fuzzers at the trust boundaries: whatever the input, each parser either accepts it or
refuses it with its own one-line error — never another exception — and the recorder's file reads back.

Each fuzzer is bounded by an example count (no deadline: a loaded machine must not fail them).
"""

from __future__ import annotations

import json
import math

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from services.io_bridge import protocol as proto
from services.motion import mission as mm
from services.recorder.mcapfile import BusMcapWriter
from services.sim.faults import KINDS, FaultError, parse_fault

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                          HealthCheck.function_scoped_fixture])

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                    st.sampled_from(["1e308", "-1e308", "nan", "inf", "1e20", "-0", "0x10", ""]))
json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.floats(allow_nan=False), st.integers(), st.text()),
                           lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                  st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                           max_leaves=20)


@FUZZ
@given(kind=st.sampled_from([*KINDS, "nope"]),
       params=st.dictionaries(st.sampled_from(["start", "duration", "value", "sigma", "factor", "channel", "pack",
                                               "relay", "state", "wheel", "x"]), numbers.map(str), max_size=5))
def test_fault_specs_parse_or_fail_in_one_line(kind, params):
    spec = f"{kind}:" + ",".join(f"{k}={v}" for k, v in params.items())
    try:
        fault = parse_fault(spec)
    except FaultError as exc:
        assert "\n" not in str(exc)
        return
    assert 0.0 <= fault.start_s < math.inf and fault.duration_s > 0.0
    for name in ("value", "sigma", "factor"):
        if name in fault.params:
            assert math.isfinite(float(fault.params[name]))  # nothing unbounded reaches the simulator


@FUZZ
@given(data=st.fixed_dictionaries({}, optional={
    "waypoints": st.lists(st.lists(numbers.filter(lambda v: not isinstance(v, str)), min_size=1, max_size=3),
                          max_size=6),
    "laps": st.one_of(st.integers(-5, 20_000), st.floats(), st.text(max_size=3)),
    "speed_m_s": numbers, "goal_tolerance_m": numbers, "frame": st.sampled_from(["enu", "lla", "x"]),
    "origin": json_values, "name": json_values, "extra": json_values}))
@example(data={"waypoints": [[0.0, 0.0], [0.0, 2.3034059617449148e-272]]})  # found here: a path of repeated points
def test_missions_parse_or_fail_in_one_line(data):
    try:
        mission = mm.parse(data, "fuzz.json")
    except mm.MissionError as exc:
        assert "\n" not in str(exc) and "fuzz.json" in str(exc)
        return
    tracker = mm.PathTracker(mission)  # an accepted mission can always be tracked …
    assert 0.0 < tracker.length <= mm.MAX_PATH_M  # … and stays within its bounds
    assert float(abs(mission.waypoints).max()) <= mm.ENU_EXTENT_M


@FUZZ
@given(current=st.integers(0, 255), requests=st.lists(st.integers(0, 255), min_size=1, max_size=8))
def test_relay_interlock_never_darkens_the_bus_without_an_estop(current, requests):
    lock = proto.RelayInterlock(current)
    t = 0
    for request in requests:
        lit = lock.outputs != 0
        lock.command(request, t)
        assert lock.outputs != 0 or not lit or request & proto.RELAY_ESTOP
        t += proto.RELAY_SETTLE_MS // 2
        lit = lock.outputs != 0
        lock.poll(t)
        assert lock.outputs != 0 or not lit or request & proto.RELAY_ESTOP


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(samples=st.lists(st.tuples(st.sampled_from(["hpr/r1/io/power", "hpr/r1/gps/fix", "hpr/r1/power/events",
                                                   "hpr/r1/x/y"]),
                                  st.one_of(st.binary(max_size=200), json_values.map(lambda v: json.dumps(v).encode()),
                                            st.builds(lambda s, q: f'{{"stamp":{s},"seq":{q}}}'.encode(),
                                                      numbers, numbers)),
                                  st.sampled_from(["application/json", "application/json;PowerSample",
                                                   "application/json;Event", "zenoh/bytes", ""]),
                                  st.integers(0, 2**63)), min_size=1, max_size=30))
def test_recorder_files_always_read_back(tmp_path_factory, samples):
    path = tmp_path_factory.mktemp("fuzz") / "f.mcap"
    w = BusMcapWriter(path, fsync=False)
    for key, payload, encoding, log_time in samples:
        w.write(key, payload, encoding, log_time)
    w.close()
    with open(path, "rb") as f:
        got = [(c.topic, msg.data) for _s, c, msg in make_reader(f).iter_messages()
               if not c.topic.startswith("foxglove/")]
    assert sorted(got) == sorted((k, p) for k, p, _e, _t in samples)
