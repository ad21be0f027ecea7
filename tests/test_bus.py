"""Bus and runner over a real loopback Zenoh network (separate processes, no mocks)."""

from __future__ import annotations

import json
import socket
import threading
import time

import zenoh

from common import bus, keys
from common import messages as m
from tests.conftest import plain_client, spawn, stop, wait_linked, wait_matched, wait_until
from tests.examples import examples


def topic_of(msg: m.Message) -> tuple[keys.Topic, dict]:
    """The topic an example travels on, with its placeholders filled."""
    if isinstance(msg, m.Diagnostics):
        return keys.DIAGNOSTICS, {"service": "test"}
    if isinstance(msg, m.Event):
        return keys.EVENTS, {"service": "test"}
    topic = next(t for t in keys.ALL_TOPICS if t.model is type(msg))
    return topic, ({"pack": "battery1"} if "{pack}" in topic.suffix else {})


def listening(host: str, port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex((host, port)) == 0


def test_two_processes_exchange_every_message_type(session, rendezvous):
    peer = spawn(["-m", "tests.bus_peer", rendezvous])
    try:
        assert bus.wait_for_liveliness(session, keys.health_token("t1", "bus_peer"), 15), "peer never came up"
        b1 = bus.Bus(session, "t1")
        b2 = bus.Bus(session, "t2")
        got: dict[str, m.Message] = {}
        lock = threading.Lock()
        for msg in examples():
            topic, params = topic_of(msg)

            def on(msg_in, key, _lock=lock):
                with _lock:
                    got[type(msg_in).__name__] = msg_in
            b2.subscribe(topic, on, **params)
        pubs = [(b1.publisher(*[topic_of(x)[0]], **topic_of(x)[1]), x) for x in examples()]
        # the peer's subscriptions have reached us; ours reached it before our first put (in order on the link)
        assert all(wait_matched(session, pub.key) for pub, _x in pubs), "the peer's subscriptions never arrived"
        for pub, msg in pubs:
            pub.put(msg.model_copy())
        assert wait_until(lambda: len(got) == len(m.ALL_MODELS), 10), sorted(set(m.MODELS_BY_NAME) - set(got))
        for msg in examples():
            assert got[type(msg).__name__] == msg
        b1.close()
        b2.close()
    finally:
        stop(peer)


def test_late_subscriber_and_start_order(rendezvous):
    """A service started before any peer still finds the others (retrying the rendezvous)."""
    svc = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous])
    try:
        # the service has bound the rendezvous before we arrive
        host, port = rendezvous.removeprefix("tcp/").rsplit(":", 1)
        assert wait_until(lambda: listening(host, int(port)), 15), "the service never bound the rendezvous"
        s = bus.open_session(None, rendezvous)
        try:
            assert bus.wait_for_liveliness(s, keys.health_token("t1", "example"), 15)
            b = bus.Bus(s, "t1")
            cmds: list[m.MotorCommand] = []
            b.subscribe(keys.MOTOR_CMD, lambda msg, _k: cmds.append(msg))
            pub = b.publisher(keys.WHEELS)
            assert wait_matched(s, pub.key), "the service's subscription never arrived"
            for i in range(20):
                pub.put(m.WheelSpeeds(stamp=i + 1, seq=0, left_rad_s=10.0, right_rad_s=5.0, left_counts=1,
                                      right_counts=1, dt_s=0.01, step=i))
                time.sleep(0.005)
            assert wait_until(lambda: len(cmds) == 20, 5), len(cmds)
            assert [c.answers_step for c in cmds] == list(range(20))
            assert cmds[0].left_v == 1.0
            b.close()
        finally:
            s.close()
    finally:
        stop(svc)


def test_malformed_input_rejected_and_counted(rendezvous):
    svc = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous])
    client = None
    try:
        s = bus.open_session(None, rendezvous)
        assert bus.wait_for_liveliness(s, keys.health_token("t1", "example"), 15)
        client = plain_client(rendezvous)
        key = keys.WHEELS.key("t1")
        diags: list[m.Diagnostics] = []
        cmds: list[m.MotorCommand] = []
        b = bus.Bus(s, "t1")
        b.subscribe(keys.DIAGNOSTICS, lambda msg, _k: diags.append(msg), service="example")
        b.subscribe(keys.MOTOR_CMD, lambda msg, _k: cmds.append(msg))
        good = examples()[0]
        assert wait_matched(client, key) and wait_linked(s, "t1", "example", []), "the service is not reachable"
        bad_payloads = [
            (b"{not json", None),
            (json.dumps({"hello": 1}).encode(), None),                                   # wrong schema
            (good.model_dump_json().replace('"left_rad_s":10.0', '"left_rad_s":NaN').encode(), None),
            (json.dumps({**good.model_dump(), "extra": 1}).encode(), None),              # unknown field
            (good.model_dump_json().encode(), "application/json;PowerSample"),          # named other schema
            (b"\xff\xfe\x00", "application/octet-stream"),
        ]
        for i in range(5):
            for payload, enc in bad_payloads:
                client.put(key, payload, encoding=zenoh.Encoding(enc) if enc else None)
            client.put(key, good.model_copy(update={"seq": i}).model_dump_json().encode(),
                       encoding=zenoh.Encoding("application/json;WheelSpeeds"))
            time.sleep(0.01)
        assert wait_until(lambda: len(cmds) == 5, 5), len(cmds)
        assert wait_until(lambda: diags and diags[-1].counters.get("rejected", 0) == 30, 5), diags[-1:]
        assert diags[-1].counters["rejected:io/wheels"] == 30
        assert svc.poll() is None, "service died on bad input"
        b.close()
        s.close()
    finally:
        if client is not None:
            client.close()
        out_t = stop(svc)
        assert out_t < 5
    out = svc.stdout.read()
    # logged once per key per minute, not 30 times
    assert out.count("rejected payload on hpr/t1/io/wheels") == 1, out


def test_liveliness_and_prompt_sigterm(session, rendezvous):
    seen: list[tuple[str, str]] = []
    session.liveliness().declare_subscriber(
        keys.health_pattern("t1"), lambda s: seen.append((str(s.key_expr), str(s.kind))), history=True)
    svc = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous])
    assert wait_until(lambda: any("PUT" in k for _, k in seen), 15), seen
    assert seen[0][0] == keys.health_token("t1", "example")
    took = stop(svc)
    assert svc.returncode == 0, svc.stdout.read()
    assert took < 5.0, f"SIGTERM took {took:.2f} s"
    assert wait_until(lambda: any("DELETE" in k for _, k in seen), 5), seen
    print(f"SIGTERM to exit: {took * 1000:.0f} ms")


def test_fatal_error_is_one_line_and_nonzero(rendezvous, tmp_path):
    cfg = tmp_path / "robot.toml"
    cfg.write_text('[example]\ndevice = "/dev/ttyNOPE"\n')
    p = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--config", str(cfg)])
    out, _ = p.communicate(timeout=20)
    assert p.returncode == 2
    assert out.strip().splitlines()[-1] == "example: error: device /dev/ttyNOPE: no such device"
    cfg.write_text('[example]\ndevise = "typo"\n')
    p = spawn(["-m", "tests.example_service", "--rendezvous", rendezvous, "--config", str(cfg)])
    out, _ = p.communicate(timeout=20)
    assert p.returncode == 2 and f"{cfg}: example.devise: Extra inputs are not permitted" in out
