"""common.bus LocalRoute: services sharing one session hand typed messages to each other as objects.

On a real Zenoh session, with a second session (another process's view) on the same loopback bus:
a local subscriber gets the published object itself, once; remote subscribers still get the bytes;
remote samples still reach the local subscriptions; the future-stamp check and the model check
apply as on the wire; ``Latest`` keeps the newest of local and remote.
"""

from __future__ import annotations

import pytest

from common import bus, keys
from common.messages import CollapseAlarm, PowerSample, PowerState, SourceReading, WheelSpeeds
from tests.conftest import wait_until

ROBOT = "lr1"


def wheels(seq: int, stamp: int | None = None) -> WheelSpeeds:
    return WheelSpeeds(stamp=stamp if stamp is not None else seq, seq=seq, left_rad_s=1.0, right_rad_s=1.0,
                       left_counts=1, right_counts=1, dt_s=0.01)


def power(seq: int, bus_v: float) -> PowerSample:
    src = SourceReading(voltage=bus_v, current=0.0)
    return PowerSample(stamp=seq, seq=seq, bus_v=bus_v, load_a=0.0, battery1=src, battery2=src, supercap=src,
                       fuel_cell=src)


def alarm(pack: str) -> CollapseAlarm:
    return CollapseAlarm(stamp=5, seq=0, pack=pack, window=1, feature=0.0, output1=0.0, output2=0.0, gamma=0.0,
                         alarm=False, vt_alarm=False, ct_alarm=False, soc_cc=1.0, voltage=24.0)


@pytest.fixture
def two_sessions(rendezvous):
    here = bus.open_session(None, rendezvous)
    there = bus.open_session(None, rendezvous)
    seen = []  # the remote side is linked once its subscriber gets what this side publishes
    probe = there.declare_subscriber(keys.SIM_CLOCK.key(ROBOT) + "/probe", lambda s: seen.append(s))
    pub = here.declare_publisher(keys.SIM_CLOCK.key(ROBOT) + "/probe")
    assert wait_until(lambda: seen or pub.put(b"x") and False, 10, period=0.05), "sessions never linked"
    probe.undeclare()
    yield here, there
    there.close()
    here.close()


def test_local_subscriber_gets_the_object_once_and_remote_ones_the_bytes(two_sessions):
    here, there = two_sessions
    route = bus.LocalRoute()
    publisher_bus = bus.Bus(here, ROBOT, local=route)
    subscriber_bus = bus.Bus(here, ROBOT, local=route)
    got: list[WheelSpeeds] = []
    subscriber_bus.subscribe(keys.WHEELS, lambda m, _k: got.append(m))
    remote: list[WheelSpeeds] = []
    bus.Bus(there, ROBOT).subscribe(keys.WHEELS, lambda m, _k: remote.append(m))
    pub = publisher_bus.publisher(keys.WHEELS)
    # the remote subscription is known here once a sample reaches it (declarations take a moment)
    assert wait_until(lambda: remote or pub.put(wheels(100)) and False, 10, period=0.05), "remote never linked"
    got.clear()
    remote.clear()
    sent = [pub.put(wheels(i)) for i in range(1, 21)]
    assert wait_until(lambda: len(remote) == 20, 10), len(remote)
    assert len(got) == 20, "a local sample was delivered twice, or lost"
    assert all(a is b for a, b in zip(got, sent, strict=True)), "local subscribers get the object itself"
    assert [m.seq for m in remote] == list(range(1, 21)) and remote[0] == sent[0] and remote[0] is not sent[0]
    # and what another process publishes still reaches the local subscription, decoded
    far = bus.Bus(there, ROBOT).publisher(keys.WHEELS)
    assert wait_until(lambda: len(got) > 20 or far.put(wheels(99)) and False, 10, period=0.05)
    assert got[20].seq == 99 and got[20] is not sent[-1]


def test_local_delivery_keeps_the_wire_checks(two_sessions):
    here, _there = two_sessions
    route = bus.LocalRoute()
    clock = {"now": 1_000_000_000}
    receiver = bus.Bus(here, ROBOT, local=route, clock_ns=lambda: clock["now"])
    got: list = []
    receiver.subscribe(keys.WHEELS, lambda m, _k: got.append(m))
    pub = bus.Bus(here, ROBOT, local=route).publisher(keys.WHEELS)
    pub.put(wheels(1, stamp=clock["now"]))
    pub.put(wheels(2, stamp=clock["now"] + 3_600_000_000_000))  # an hour ahead of the receiver's clock
    assert [m.seq for m in got] == [1]
    assert receiver.rejects.total == 1 and receiver.rejects.snapshot() == {keys.WHEELS.key(ROBOT): 1}
    # a wildcard subscription gets every matching local key, with the key it came on
    alarms: list[str] = []
    receiver.subscribe(keys.COLLAPSE, lambda _m, k: alarms.append(k))
    for pack in ("battery1", "battery2"):
        bus.Bus(here, ROBOT, local=route).publisher(keys.COLLAPSE, pack=pack).put(alarm(pack))
    assert alarms == [keys.COLLAPSE.key(ROBOT, pack="battery1"), keys.COLLAPSE.key(ROBOT, pack="battery2")]


def test_latest_takes_the_newest_of_local_and_remote(two_sessions):
    here, there = two_sessions
    route = bus.LocalRoute()
    latest = bus.Bus(here, ROBOT, local=route).latest(keys.POWER)
    local_pub = bus.Bus(here, ROBOT, local=route).publisher(keys.POWER)
    assert latest.take() is None
    local_pub.put(power(1, 24.0))
    local_pub.put(power(2, 23.0))
    taken = latest.take()
    assert taken is not None and taken.bus_v == 23.0 and latest.take() is None
    far = bus.Bus(there, ROBOT).publisher(keys.POWER)
    assert wait_until(lambda: far.put(power(3, 22.0)) and False or (m := latest.take()) is not None
                      and m.bus_v == 22.0, 10, period=0.05), "the remote sample never became the newest"
    far.put(power(4, 22.5))  # the last from there (one publisher: in order), then none in flight
    assert wait_until(lambda: (m := latest.take()) is not None and m.bus_v == 22.5, 10)
    local_pub.put(power(5, 21.0))
    taken = latest.take()
    assert taken is not None and taken.bus_v == 21.0 and latest.take() is None


def test_a_put_goes_through_zenoh_only_while_a_remote_subscriber_matches(two_sessions):
    here, there = two_sessions
    route = bus.LocalRoute()
    local: list[WheelSpeeds] = []
    bus.Bus(here, ROBOT, local=route).subscribe(keys.WHEELS, lambda m, _k: local.append(m))
    pub = bus.Bus(here, ROBOT, local=route).publisher(keys.WHEELS)
    assert not pub.sends, "only a local subscriber: nothing to send"
    pub.put(wheels(1))
    assert [m.seq for m in local] == [1]
    remote: list[WheelSpeeds] = []
    far = bus.Bus(there, ROBOT)
    sub = far.subscribe(keys.WHEELS, lambda m, _k: remote.append(m))
    assert wait_until(lambda: pub.sends, 10), "the remote subscriber was never matched"
    pub.put(wheels(2))
    assert wait_until(lambda: remote, 10) and remote[0].seq == 2
    sub.undeclare()
    assert wait_until(lambda: not pub.sends, 10)
    assert [m.seq for m in local] == [1, 2]


def test_put_values_sends_the_message_of_its_values_and_locals_get_the_validated_model(two_sessions):
    here, there = two_sessions
    route = bus.LocalRoute()
    got: list[PowerSample] = []
    bus.Bus(here, ROBOT, local=route).subscribe(keys.POWER, lambda m, _k: got.append(m))
    raw: list[bytes] = []
    there.declare_subscriber(keys.POWER.key(ROBOT), lambda s: raw.append(s.payload.to_bytes()))
    pub = bus.Bus(here, ROBOT, local=route, clock_ns=lambda: 42).publisher(keys.POWER)

    def values(bus_v: float) -> tuple[float, ...]:   # bus_v, load_a, four sources' V and I, two motors
        return (bus_v, 2.5, bus_v, -1.25, 23.9, 0.0, 24.1, 1e-05, 30.5, 0.125, 0.5, 0.0)

    assert wait_until(lambda: raw or pub.put_values(7, values(24.0)) and False, 10, period=0.05), "remote never linked"
    raw.clear()
    got.clear()
    first = pub.seq
    volts = (24.0, 23.123456789, 1e-05, 33.0, -0.0, 99.99999999999999)
    for i, v in enumerate(volts):
        pub.put_values(0 if i % 2 else 1000 + i, values(v))
    assert wait_until(lambda: len(raw) == len(volts), 10), len(raw)
    models = [PowerSample.model_validate_json(b) for b in raw]
    assert [m.seq for m in models] == list(range(first, first + len(volts)))
    assert [m.stamp for m in models] == [1000, 42, 1002, 42, 1004, 42]            # 0: the publisher's clock
    assert [m.bus_v for m in models] == list(volts)                                # floats read back exactly
    assert all(m.supercap.current == 1e-05 and m.fuel_cell.voltage == 30.5 for m in models)
    assert models[0] == PowerSample(stamp=1000, seq=first, bus_v=24.0, load_a=2.5, motor_left_a=0.5,
                                    battery1=SourceReading(voltage=24.0, current=-1.25),
                                    battery2=SourceReading(voltage=23.9, current=0.0),
                                    supercap=SourceReading(voltage=24.1, current=1e-05),
                                    fuel_cell=SourceReading(voltage=30.5, current=0.125), motor_right_a=0.0)
    assert got == models and all(type(m) is PowerSample for m in got)


def test_flat_json_takes_numbers_only():
    with pytest.raises(TypeError, match="PowerState"):
        bus.FlatJson(PowerState)
